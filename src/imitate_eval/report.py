"""Tables, plots and ``report.md`` of a run, rebuilt from the run directory's own files.

Everything here is a function of ``frames.parquet`` and ``summary.json`` (cli-contract.md, "Output
of map"), so ``imitate-eval report RUN_DIR`` reproduces a finished run's report byte for byte:

* ``joint_errors.csv``: the paper's Table 1 (Section 7.1.2), mean and maximum of
  ``|robot_J - human_J|`` per joint (the robot against the human skeleton model) and the phase of
  the maximum: ``D`` double support, ``S`` single support, ``*`` mode switch, ``W`` walking.
* ``trajectories_left.png``, ``trajectories_right.png``: Figures 11 and 12, the six key joints of
  one side, human skeleton model against robot over time.
* ``similarity.png``: Figure 13, the WBF and LLF indices (eqs. 44, 46) over time.
* ``similarity_links.png``: Figures 14 and 15, the per-link coefficients of both methods.
* ``report.md``: deterministic Markdown (no dates, no timings) headed by the tool and library
  versions, robot and settings recorded in ``summary.json``.

The phases of the run are shaded on every time plot, so the paper's observations (e.g. the
leg-joint errors of the mode switch, the WBF drop in single support) can be read off directly.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from .atomic import write_atomic, write_text_atomic
from .errors import RunDirectoryError

#: The paper's twelve key joints, in the order of its Table 1 (left side, then right side): NAO's
#: names, which are also the roles (``robot_description.ROLES``) another robot's joints play.
KEY_JOINTS: tuple[str, ...] = (
    "LShoulderPitch", "LShoulderRoll", "LElbowRoll", "LHipRoll", "LHipPitch", "LKneePitch",
    "RShoulderPitch", "RShoulderRoll", "RElbowRoll", "RHipRoll", "RHipPitch", "RKneePitch",
)

#: Motion modes of ``frames.parquet`` and their Table-1 letters (``*`` marks the mode switch).
PHASE_LETTER: dict[str, str] = {"double": "D", "switch": "*", "single": "S", "walking": "W"}
PHASE_LABEL: dict[str, str] = {"double": "double support", "switch": "mode switch",
                               "single": "single support", "walking": "walking"}
# Light, colour-blind-safe backgrounds (Okabe-Ito hues), distinct from the data lines.
_PHASE_COLOUR: dict[str, str] = {"double": "#56B4E9", "switch": "#E69F00",
                                 "single": "#009E73", "walking": "#CC79A7"}
_PHASE_ALPHA = 0.15

#: The ten links of the similarity evaluation, in the column order of frames.parquet.
_LINK_LABEL: dict[str, str] = {
    "LUpperArm": "left upper arm", "RUpperArm": "right upper arm",
    "LLowerArm": "left lower arm", "RLowerArm": "right lower arm",
    "LThigh": "left thigh", "RThigh": "right thigh", "LTibia": "left tibia",
    "RTibia": "right tibia", "Torso": "torso", "Head": "head",
}

JOINT_ERROR_COLUMNS = ("joint", "mean_abs_error_rad", "max_abs_error_rad", "max_phase",
                       "max_time_s", "limit_mean_abs_error_rad", "limit_max_abs_error_rad",
                       "tracking_mean_abs_error_rad", "tracking_max_abs_error_rad",
                       "frames_compared", "frames_skipped", "role")
TRUTH_ERROR_COLUMNS = ("joint", "mapping_mean_abs_error_rad", "mapping_max_abs_error_rad",
                       "robot_mean_abs_error_rad", "robot_max_abs_error_rad", "frames_compared",
                       "role")

FRAMES_FILE = "frames.parquet"
SUMMARY_FILE = "summary.json"
JOINT_ERRORS_FILE = "joint_errors.csv"
REPORT_FILE = "report.md"
FIGURES: dict[str, str] = {
    "trajectories_left.png": "Left key joints, human skeleton model vs robot (paper Figure 11)",
    "trajectories_right.png": "Right key joints, human skeleton model vs robot (paper Figure 12)",
    "similarity.png": "WBF and LLF similarity indices over time (paper Figure 13)",
    "similarity_links.png": "Per-link WBF and LLF coefficients (paper Figures 14 and 15)",
    "support_polygon.png": "Support polygon, centre of mass and zero-moment point: top view and "
                           "margins over time",
}
ANIMATION_CAPTION = "The motion: demonstrator and robot side by side"
#: ``report_markdown``'s default: no animation was written by the caller.
ANIMATION_NOT_WRITTEN = "not written"

#: Columns every frames.parquet must have for the report to be built.
REQUIRED_FRAME_COLUMNS = ("frame", "time_s", "mode", "wbf", "llf")

_FIGURE_DPI = 100


# --------------------------------------------------------------------------------------------
# Tables
# --------------------------------------------------------------------------------------------

def run_roles(summary: Mapping[str, Any] | None) -> dict[str, str]:
    """Robot joint -> role, from ``summary.json``'s ``joint_roles``, which lists the joints whose
    role is not their own name (none for NAO, and none in a run made before roles): every other
    joint plays its own name."""
    roles = (summary or {}).get("joint_roles")
    return {str(k): str(v) for k, v in roles.items()} if isinstance(roles, Mapping) else {}


def role_of(joint: str, roles: Mapping[str, str] | None) -> str:
    """The role a joint plays (its own name where the run records none)."""
    return (roles or {}).get(joint, joint)


def joint_label(joint: str, roles: Mapping[str, str] | None) -> str:
    """``LShoulderYaw (LShoulderRoll)``: a joint with the role it plays, where that differs."""
    role = role_of(joint, roles)
    return joint if role == joint else f"{joint} ({role})"


def key_joints(have: Sequence[str], roles: Mapping[str, str] | None = None) -> list[str]:
    """The robot joints among ``have`` that play the paper's key roles, in Table-1 order."""
    by_role = {role_of(joint, roles): joint for joint in have}
    return [by_role[role] for role in KEY_JOINTS if role in by_role]


def driven_joints(frames, roles: Mapping[str, str] | None = None) -> list[str]:
    """Joints with both ``robot_J`` and ``human_J`` columns (``frames``: a table or a mapping
    of its columns): those playing the key roles in
    Table-1 order first (``roles``: robot joint -> role, :func:`run_roles`), then the others in
    the order of their ``robot_J`` columns."""
    have = [c[len("robot_"):] for c in frames
            if c.startswith("robot_") and f"human_{c[len('robot_'):]}" in frames]
    key = key_joints(have, roles)
    return key + [j for j in have if j not in key]


def phase_letters(modes: Iterable[Any]) -> np.ndarray:
    """``(n,)`` Table-1 letters of the frames' modes; an unknown mode is a RunDirectoryError."""
    modes = list(modes)
    letters = [PHASE_LETTER.get(mode) if isinstance(mode, str) else None for mode in modes]
    if None in letters:
        row = letters.index(None)
        raise RunDirectoryError(f"{FRAMES_FILE} row {row}: mode {modes[row]!r} is not one of "
                                f"{', '.join(PHASE_LETTER)}")
    return np.array(letters, dtype=object)


def _abs_error_stats(errors_rad: np.ndarray) -> tuple[float, float, int | None, int]:
    """(mean, max, row of the max or None, frames compared) of the finite entries."""
    finite = np.isfinite(errors_rad)
    n = int(np.count_nonzero(finite))
    if n == 0:
        return math.nan, math.nan, None, 0
    masked = np.where(finite, errors_rad, -np.inf)
    row = int(np.argmax(masked))
    return float(errors_rad[finite].mean()), float(errors_rad[row]), row, n


def joint_error_table(frames: pd.DataFrame,
                      roles: Mapping[str, str] | None = None) -> pd.DataFrame:
    """The paper's Table 1: ``|robot_J - human_J|`` per driven joint over the evaluated frames,
    and its two causes.

    Args:
        frames: a frames.parquet table (``mode``, ``time_s``, ``robot_J``, ``human_J``,
            ``target_J`` columns; ``evaluated`` where the run has it).
        roles: robot joint -> the role it plays (:func:`run_roles`); the key roles' joints come
            first and each row names its role.

    Returns:
        One row per joint (key joints first, in Table-1 order, then the other driven joints):
        ``joint``, ``mean_abs_error_rad``, ``max_abs_error_rad`` (rad, the paper's total: robot
        against the human skeleton model), ``max_phase`` (the letter of the frame's mode where
        the maximum occurred, the first such frame on ties; empty when no frame could be
        compared), ``max_time_s`` (that frame's time), ``limit_*`` (``|human_J - target_J|``:
        what the robot's joint limits cost, the target being the human angle clamped) and
        ``tracking_*`` (``|target_J - robot_J|``: what tracking, balance and the mode filters
        cost), ``frames_compared`` and ``frames_skipped`` (evaluated frames where ``human_J``
        or ``robot_J`` is missing, NaN, are skipped for that joint and counted). Frames where
        the robot still settles from its initial posture (``evaluated`` false) are left out.
        Differences of angles are taken the shorter way round (:func:`pipeline.angle_error`).
    """
    table = pd.DataFrame(joint_error_rows(frames, roles), columns=list(JOINT_ERROR_COLUMNS))
    return table.astype({"frames_compared": "int64", "frames_skipped": "int64"})


def joint_error_rows(frames: pd.DataFrame,
                     roles: Mapping[str, str] | None = None) -> list[tuple]:
    """The rows of :func:`joint_error_table`, as tuples of its columns (``frames``: the table or
    a mapping of its columns, ``pipeline.RunResult.columns``; a batch row needs no DataFrame)."""
    from .pipeline import angle_error, column, evaluated_mask

    judged = evaluated_mask(frames)
    letters = phase_letters(column(frames, "mode", object)[judged])
    time_s = column(frames, "time_s")[judged]
    rows = []
    for joint in driven_joints(frames, roles):
        robot = column(frames, f"robot_{joint}")[judged]
        human = column(frames, f"human_{joint}")[judged]
        mean, peak, row, n = _abs_error_stats(angle_error(robot, human))
        split = []
        if f"target_{joint}" in frames:
            target = column(frames, f"target_{joint}")[judged]
            for a, b in ((human, target), (target, robot)):
                split += list(_abs_error_stats(angle_error(a, b))[:2])
        else:
            split = [math.nan] * 4
        rows.append((joint, mean, peak, "" if row is None else letters[row],
                     math.nan if row is None else float(time_s[row]), *split, n,
                     len(time_s) - n, role_of(joint, roles)))
    return rows


def truth_error_table(frames: pd.DataFrame,
                      roles: Mapping[str, str] | None = None) -> pd.DataFrame:
    """Errors against the ground truth ``true_J`` of synthetic demonstrators, per joint.

    ``mapping_*`` is ``|target_J - true_J|`` (what GA-LVVJ recovered, after clamping),
    ``robot_*`` is ``|robot_J - true_J|`` (what the robot finally did), over the evaluated
    frames; NaN frames are skipped. Joints in the same order as :func:`joint_error_table`
    (``roles`` as there; a truth posed for another robot is already named after this robot's
    joints, by role: ``pipeline.robot_truth``); empty when there is no ``true_J``.
    """
    table = pd.DataFrame(truth_error_rows(frames, roles), columns=list(TRUTH_ERROR_COLUMNS))
    return table.astype({"frames_compared": "int64"})


def truth_error_rows(frames: pd.DataFrame,
                     roles: Mapping[str, str] | None = None) -> list[tuple]:
    """The rows of :func:`truth_error_table` as tuples (as :func:`joint_error_rows`)."""
    from .pipeline import angle_error, column, evaluated_mask

    judged = evaluated_mask(frames)
    truth = [c[len("true_"):] for c in frames if c.startswith("true_")]
    key = key_joints(truth, roles)
    ordered = key + [j for j in truth if j not in key]
    rows = []
    for joint in ordered:
        true = column(frames, f"true_{joint}")[judged]
        stats = []
        compared = 0
        for prefix in ("target_", "robot_"):
            if f"{prefix}{joint}" in frames:
                mean, peak, _, n = _abs_error_stats(
                    angle_error(column(frames, f"{prefix}{joint}")[judged], true))
                compared = max(compared, n)
            else:
                mean, peak = math.nan, math.nan
            stats += [mean, peak]
        rows.append((joint, *stats, compared, role_of(joint, roles)))
    return rows


def phase_similarity_table(frames: pd.DataFrame) -> pd.DataFrame:
    """Mean and minimum WBF and LLF per phase over the evaluated frames (the paper quotes these
    per phase, Section 7.1.4)."""
    from .pipeline import evaluated_rows

    frames = evaluated_rows(frames)
    letters = phase_letters(frames["mode"])
    rows = []
    for mode, letter in PHASE_LETTER.items():
        mask = letters == letter
        if not mask.any():
            continue
        row: list[Any] = [mode, int(mask.sum())]
        for column in ("wbf", "llf"):
            values = frames[column].to_numpy(dtype=float)[mask]
            values = values[np.isfinite(values)]
            row += ([float(values.mean()), float(values.min())] if values.size
                    else [math.nan, math.nan])
        rows.append(row)
    return pd.DataFrame(rows, columns=["phase", "frames", "mean_wbf", "min_wbf", "mean_llf",
                                       "min_llf"])


# --------------------------------------------------------------------------------------------
# Plots
# --------------------------------------------------------------------------------------------

def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _phase_runs(frames: pd.DataFrame) -> list[tuple[str, float, float]]:
    """Contiguous runs of one mode as (mode, start time, end time) in seconds; a run ends where
    the next one starts, the last at the last frame."""
    modes = frames["mode"].to_numpy(dtype=object)
    time_s = frames["time_s"].to_numpy(dtype=float)
    if len(modes) == 0:
        return []
    starts = np.flatnonzero(np.r_[True, modes[1:] != modes[:-1]])
    ends = np.r_[starts[1:], len(modes) - 1]
    return [(str(modes[s]), float(time_s[s]), float(time_s[e]))
            for s, e in zip(starts, ends, strict=True)]


def _shade_phases(ax, runs: Sequence[tuple[str, float, float]]) -> None:
    """One collection of full-height bands per mode (a long session has hundreds of runs, and
    one ``axvspan`` each costs milliseconds)."""
    from matplotlib.collections import PolyCollection

    bands: dict[str, list] = {}
    for mode, start, end in runs:
        bands.setdefault(mode, []).append([(start, 0.0), (end, 0.0), (end, 1.0), (start, 1.0)])
    for mode, rectangles in bands.items():
        ax.add_collection(PolyCollection(
            rectangles, facecolors=_PHASE_COLOUR.get(mode, "#999999"), alpha=_PHASE_ALPHA,
            linewidths=0, zorder=0, transform=ax.get_xaxis_transform()), autolim=False)



def _phase_handles(runs: Sequence[tuple[str, float, float]]) -> list:
    from matplotlib.patches import Patch

    present = {mode for mode, _, _ in runs}
    return [Patch(facecolor=_PHASE_COLOUR[m], alpha=_PHASE_ALPHA * 2, label=PHASE_LABEL[m])
            for m in PHASE_LETTER if m in present]


def _save_figure(fig, path: str | Path) -> Path:
    plt = _pyplot()

    def save(tmp: Path) -> None:
        # No Software/date chunks: the same run gives byte-identical PNGs.
        fig.savefig(tmp, format="png", dpi=_FIGURE_DPI, metadata={"Software": None})

    try:
        return write_atomic(path, save)
    finally:
        plt.close(fig)


def _figure(nrows: int, ncols: int, size_in: tuple[float, float], *, sharex: bool = True,
            **margins: float):
    """A grid of axes with fixed margins (fractions of the figure; a layout engine would cost
    more time than the drawing and gain nothing on fixed-size figures)."""
    plt = _pyplot()
    grid = {"left": 0.08, "right": 0.98, "top": 0.92, "bottom": 0.12, "hspace": 0.35,
            "wspace": 0.2, **margins}
    fig, axes = plt.subplots(nrows, ncols, figsize=size_in, sharex=sharex, squeeze=False,
                             gridspec_kw=grid)
    return fig, axes


def _figure_legend(fig, handles: list) -> None:
    fig.legend(handles=handles, loc="lower center", bbox_to_anchor=(0.5, 0.0), ncols=6,
               fontsize="small", frameon=False)


def _first_handles(axes) -> list:
    """Line handles of the first subplot that drew any (for one figure-wide legend)."""
    for ax in axes.ravel():
        handles = ax.get_legend_handles_labels()[0]
        if handles:
            return handles
    return []


def _side_joints(side: str, frames: pd.DataFrame,
                 roles: Mapping[str, str] | None) -> tuple[str, ...]:
    """The six key roles of one side, each as the robot joint that plays it (the role's own
    name where the run has no such joint)."""
    key = side.strip().lower()
    if key in ("left", "l"):
        wanted = KEY_JOINTS[:6]
    elif key in ("right", "r"):
        wanted = KEY_JOINTS[6:]
    else:
        raise ValueError(f"side must be 'left' or 'right', got {side!r}")
    have = [c[len("robot_"):] for c in frames.columns if c.startswith("robot_")]
    by_role = {role_of(joint, roles): joint for joint in have}
    return tuple(by_role.get(role, role) for role in wanted)


def plot_trajectories(frames: pd.DataFrame, side: str, path: str | Path,
                      roles: Mapping[str, str] | None = None) -> Path:
    """Figures 11/12: the six key joints of one side, ``human_J`` and ``robot_J`` over time.

    Args:
        frames: a frames.parquet table.
        side: ``"left"`` or ``"right"``.
        path: PNG to write (atomically).
        roles: robot joint -> role (:func:`run_roles`): each panel shows the robot joint that
            plays the key role, titled with the joint's own name (and the role it plays).
    """
    joints = _side_joints(side, frames, roles)
    plt = _pyplot()
    with plt.style.context("default"):
        fig, axes = _figure(3, 2, (11.0, 8.5), top=0.93, bottom=0.1)
        runs = _phase_runs(frames)
        time_s = frames["time_s"].to_numpy(dtype=float)
        for ax, joint, letter in zip(axes.T.ravel(), joints, "abcdef", strict=True):
            _shade_phases(ax, runs)
            human, robot = f"human_{joint}", f"robot_{joint}"
            if human in frames.columns and robot in frames.columns:
                ax.plot(time_s, frames[human].to_numpy(dtype=float), color="#0072B2",
                        linewidth=1.4, label="human skeleton model")
                ax.plot(time_s, frames[robot].to_numpy(dtype=float), color="#D55E00",
                        linewidth=1.2, linestyle="--", label="robot")
            else:
                ax.text(0.5, 0.5, "not driven in this run", ha="center", va="center",
                        transform=ax.transAxes, color="0.4")
            ax.set_title(f"({letter}) {joint_label(joint, roles)}", loc="left",
                         fontsize="medium")
            ax.set_ylabel("angle (rad)")
            ax.grid(alpha=0.3)
        for ax in axes[-1]:
            ax.set_xlabel("time (s)")
        _figure_legend(fig, _first_handles(axes) + _phase_handles(runs))
        fig.suptitle(f"{'Left' if side.strip().lower()[0] == 'l' else 'Right'} key joint "
                     "angles: human skeleton model vs robot", fontsize="large")
        return _save_figure(fig, path)


def _similarity_axis_floor(values: np.ndarray) -> float:
    """Lower y limit: similarities crowd near 1, so start just below the smallest value."""
    finite = values[np.isfinite(values)]
    if finite.size == 0:
        return 0.0
    return max(-1.0, math.floor((float(finite.min()) - 0.01) * 50.0) / 50.0)


def _identical(a: np.ndarray, b: np.ndarray) -> bool:
    """True when two series agree everywhere both are finite (to 1e-12) and share their NaNs:
    drawn as two lines, one would hide the other."""
    both = np.isfinite(a) & np.isfinite(b)
    return bool(both.any() and np.array_equal(np.isfinite(a), np.isfinite(b))
                and np.max(np.abs(a[both] - b[both])) <= 1e-12)


def plot_similarity(frames: pd.DataFrame, path: str | Path) -> Path:
    """Figure 13: the WBF (eq. 44) and LLF (eq. 46) indices over time, phases shaded.

    The legend sits below the axes, where it cannot hide a dip of either index.
    """
    plt = _pyplot()
    with plt.style.context("default"):
        fig, axes = _figure(1, 1, (10.0, 4.8), top=0.9, bottom=0.2)
        ax = axes[0, 0]
        runs = _phase_runs(frames)
        _shade_phases(ax, runs)
        time_s = frames["time_s"].to_numpy(dtype=float)
        wbf = frames["wbf"].to_numpy(dtype=float)
        llf = frames["llf"].to_numpy(dtype=float)
        ax.plot(time_s, wbf, color="#0072B2", linewidth=1.4, label="WBF (whole-body focused)")
        ax.plot(time_s, llf, color="#D55E00", linewidth=1.4, label="LLF (local-link focused)")
        if _identical(wbf, llf):
            ax.text(0.99, 0.03, "WBF = LLF in every frame: one line hides the other",
                    transform=ax.transAxes, ha="right", va="bottom", fontsize="small",
                    color="0.3")
        ax.set_ylim(_similarity_axis_floor(np.r_[wbf, llf]), 1.002)
        ax.set_xlabel("time (s)")
        ax.set_ylabel("similarity index (1 = identical)")
        ax.set_title("Similarity of robot and human postures")
        ax.grid(alpha=0.3)
        _figure_legend(fig, ax.get_legend_handles_labels()[0] + _phase_handles(runs))
        return _save_figure(fig, path)


def _mark_below(ax, time_s: np.ndarray, values: np.ndarray, floor: float, colour: str) -> None:
    """Values below the axis floor as triangles on the bottom edge (the axis does not stretch
    to one outlier, and the outlier is not hidden)."""
    below = values < floor
    if below.any():
        ax.plot(time_s[below], np.full(int(below.sum()), floor), "v", color=colour,
                markersize=5, clip_on=False)


def _below_note(label: str, values: np.ndarray, floor: float, floor_fmt: str,
                min_fmt: str) -> str:
    n_below = int(np.count_nonzero(values < floor))
    return (f"{label}: {n_below} frame{'s' * (n_below > 1)} below {floor_fmt.format(floor)} "
            f"(min {min_fmt.format(float(np.nanmin(values)))})")


def _panel_note(ax, notes: Sequence[str]) -> None:
    if notes:
        ax.text(0.99, 0.04, "\n".join(notes), transform=ax.transAxes, ha="right", va="bottom",
                fontsize="x-small", color="0.2",
                bbox={"facecolor": "white", "alpha": 0.8, "linewidth": 0})


def _common_link_floor(values: np.ndarray) -> float:
    """Lower y limit shared by the per-link panels: just below the smallest value, but no
    lower than the 0.5th percentile rounded down to 0.05, so that one outlier (a link flipping
    for a frame) does not flatten every panel; the values below it are marked instead."""
    finite = values[np.isfinite(values)]
    if finite.size == 0:
        return 0.0
    robust = math.floor((float(np.percentile(finite, 0.5)) - 0.01) * 20.0) / 20.0
    return max(_similarity_axis_floor(finite), robust)


def plot_similarity_links(frames: pd.DataFrame, path: str | Path) -> Path:
    """Figures 14/15: per link, its WBF (eq. 43) and LLF (eq. 45) coefficient over time.

    Every panel has the same y range, so that panels can be compared at a glance; values below
    it are drawn as triangles on the bottom edge and counted in the panel. Where a link's WBF and
    LLF coincide (the torso, whose mother frame is the base frame itself), the panel says so.
    """
    links = [link for link in _LINK_LABEL
             if f"wbf_{link}" in frames.columns or f"llf_{link}" in frames.columns]
    series = {column: frames[column].to_numpy(dtype=float) for link in links
              for column in (f"wbf_{link}", f"llf_{link}") if column in frames.columns}
    floor = _common_link_floor(np.concatenate(list(series.values()))) if series else 0.0
    plt = _pyplot()
    with plt.style.context("default"):
        fig, axes = _figure(5, 2, (11.0, 11.0), top=0.94, bottom=0.08, hspace=0.4,
                            wspace=0.12)
        runs = _phase_runs(frames)
        time_s = frames["time_s"].to_numpy(dtype=float)
        # Row by row: left link beside its right counterpart, then torso and head.
        for ax, link in zip(axes.ravel(), _LINK_LABEL, strict=True):
            _shade_phases(ax, runs)
            drawn = {}
            for prefix, colour, label in (("wbf", "#0072B2", "WBF"), ("llf", "#D55E00", "LLF")):
                values = series.get(f"{prefix}_{link}")
                if values is not None:
                    ax.plot(time_s, values, color=colour, linewidth=1.2, label=label)
                    _mark_below(ax, time_s, values, floor, colour)
                    drawn[label] = values
            notes = []
            if link not in links:
                ax.text(0.5, 0.5, "no coefficient in this run", ha="center", va="center",
                        transform=ax.transAxes, color="0.4")
            else:
                if len(drawn) == 2 and _identical(drawn["WBF"], drawn["LLF"]):
                    notes.append("WBF = LLF (mother frame = base frame): one line")
                    drawn = {"WBF = LLF": drawn["WBF"]}
                notes += [_below_note(label, values, floor, "{:g}", "{:.2f}")
                          for label, values in drawn.items() if (values < floor).any()]
            _panel_note(ax, notes)
            ax.set_ylim(floor, 1.0 + 0.02 * (1.0 - floor))
            ax.set_title(_LINK_LABEL[link], loc="left", fontsize="medium")
            ax.grid(alpha=0.3)
        for ax in axes[:, 0]:   # one y range for all: labelled once per row
            ax.set_ylabel("cos of angle")
        for ax in axes[-1]:
            ax.set_xlabel("time (s)")
        _figure_legend(fig, _first_handles(axes) + _phase_handles(runs))
        fig.suptitle("Per-link similarity coefficients (WBF: in the common base frame, "
                     "LLF: in the mother link's frame)", fontsize="large")
        return _save_figure(fig, path)


#: Lowest margin drawn on the support-polygon figure (cm): the ZMP of a robot tracking noisy
#: Kinect targets swings metres away; such values are marked on the bottom edge instead.
_MARGIN_FLOOR_CM = -10.0


def _distinct(shapes: np.ndarray, limit: int) -> np.ndarray:
    """The distinct ``(k, 2)`` outlines among ``(n, k, 2)`` (to the millimetre), at most
    ``limit`` of them (evenly spread over the run when there are more)."""
    if len(shapes) == 0:
        return shapes
    _, first = np.unique(np.round(shapes.reshape(len(shapes), -1), 3), axis=0,
                         return_index=True)
    unique = shapes[np.sort(first)]
    if len(unique) > limit:
        unique = unique[np.linspace(0, len(unique) - 1, limit).round().astype(int)]
    return unique


def _mode_segments(ax, xy: np.ndarray, modes: np.ndarray, **style) -> None:
    """A track drawn segment by segment in the colour of the mode of each segment's start."""
    from matplotlib.collections import LineCollection

    segments = np.stack([xy[:-1], xy[1:]], axis=1)
    colours = [_PHASE_COLOUR.get(str(m), "#999999") for m in modes[:-1]]
    ax.add_collection(LineCollection(segments, colors=colours, **style))


def plot_support_polygon(frames: pd.DataFrame, path: str | Path, geometry=None,
                         safety_margin_m: float | None = None) -> Path:
    """Support polygon, feet, COM and ZMP: a top view and the margins over time.

    Left, seen from above in the world frame of the run (the robot's starting ground frame,
    x forward): the support rectangles of the soles in contact (grey outlines) and the support
    polygons (light green) where the robot stands (not while a walk slides it along), the track
    of the COM's ground projection (line) and the ZMP (dots), both coloured by mode. Right: the
    signed distance of each to the frame's support polygon boundary (> 0 inside), with the
    balancer's safety margin d_s; values below :data:`_MARGIN_FLOOR_CM` are marked on the
    bottom edge.

    Args:
        frames: a frames.parquet table (``com_x_m``, ``com_y_m``, ``com_margin_m`` and the ZMP
            columns; a figure saying what is missing is drawn without them).
        path: PNG to write.
        geometry: a :class:`~imitate_eval.replay.RobotReplay` of the run for the feet and
            polygons (None: not drawn).
        safety_margin_m: the balancer's d_s, drawn as a line when given.
    """
    plt = _pyplot()
    needed = ("com_x_m", "com_y_m", "com_margin_m")
    with plt.style.context("default"):
        fig, axes = _figure(1, 2, (12.0, 5.4), sharex=False, top=0.9, bottom=0.2, left=0.075,
                            right=0.98, wspace=0.2)
        top, margin_ax = axes[0, 0], axes[0, 1]
        runs = _phase_runs(frames)
        missing = [c for c in needed if c not in frames.columns]
        if missing:
            for ax in (top, margin_ax):
                ax.text(0.5, 0.5, f"no {missing[0]} column in this run", ha="center",
                        va="center", transform=ax.transAxes, color="0.4")
            _figure_legend(fig, _phase_handles(runs))
            return _save_figure(fig, path)
        modes = frames["mode"].to_numpy(dtype=object)
        time_s = frames["time_s"].to_numpy(dtype=float)
        com_xy = frames[["com_x_m", "com_y_m"]].to_numpy(dtype=float)
        has_zmp = "zmp_x_m" in frames.columns and "zmp_margin_m" in frames.columns
        zmp_xy = (frames[["zmp_x_m", "zmp_y_m"]].to_numpy(dtype=float) if has_zmp
                  else np.full_like(com_xy, np.nan))
        view = [com_xy]
        if geometry is not None:
            from matplotlib.collections import PolyCollection

            # Walks slide the robot along the ground, a new polygon every frame: the feet and
            # polygons are drawn where it stands (a walk's last stance is the next one's).
            sides = {"both": (0, 1), "left": (0,), "right": (1,)}
            standing = [i for i, m in enumerate(modes) if m != "walking"]
            support = frames["support"].to_numpy(dtype=object)
            contact = [geometry.sole_corners_m[i, k] for i in standing
                       for k in sides.get(str(support[i]), ())]
            feet = _distinct(np.array(contact).reshape(-1, 4, 2), 400)
            polygons = list({np.round(geometry.polygons[i].vertices_m, 3).tobytes():
                             geometry.polygons[i].vertices_m for i in standing
                             if geometry.polygons[i] is not None}.values())
            shown = polygons if len(polygons) <= 200 else [
                polygons[k] for k in np.linspace(0, len(polygons) - 1, 200).round().astype(int)]
            # Light: a standing robot has one polygon, a walking one hundreds on top of
            # each other.
            top.add_collection(PolyCollection(shown, facecolors="#009E73", edgecolors="#009E73",
                                              alpha=0.08, linewidths=0.6))
            top.add_collection(PolyCollection(feet, facecolors="none", edgecolors="0.35",
                                              linewidths=0.8))
            view.append(feet.reshape(-1, 2))
        zmp_ok = np.isfinite(zmp_xy).all(axis=1)
        # The ZMP under the COM track: it scatters far more widely and would hide it.
        top.scatter(zmp_xy[zmp_ok, 0], zmp_xy[zmp_ok, 1], s=6, marker="o", linewidths=0,
                    c=[_PHASE_COLOUR.get(str(m), "#999999") for m in modes[zmp_ok]],
                    alpha=0.6, zorder=2)
        _mode_segments(top, com_xy, modes, linewidths=1.6, zorder=3)
        points = np.concatenate(view)
        points = points[np.isfinite(points).all(axis=1)]
        if len(points):
            low, high = points.min(axis=0), points.max(axis=0)
            centre, half = (low + high) / 2, np.maximum(0.6 * (high - low), 0.03)
            # Equal scales on both axes, the view widened along the short side to fill the box.
            box = top.get_position()
            width_in, height_in = fig.get_size_inches()
            box_ratio = (box.height * height_in) / (box.width * width_in)
            half = np.maximum(half, [half[1] / box_ratio, half[0] * box_ratio])
            top.set_xlim(centre[0] - half[0], centre[0] + half[0])
            top.set_ylim(centre[1] - half[1], centre[1] + half[1])
            beyond = zmp_ok & ((np.abs(zmp_xy[:, 0] - centre[0]) > half[0])
                               | (np.abs(zmp_xy[:, 1] - centre[1]) > half[1]))
            if beyond.any():
                _panel_note(top, [f"{int(beyond.sum())} of {int(zmp_ok.sum())} ZMP points lie "
                                  "beyond this view"])
        top.set_xlabel("x (m, forward at the start)")
        top.set_ylabel("y (m, left at the start)")
        top.set_title("Top view: feet, support polygons, COM and ZMP", loc="left",
                      fontsize="medium")
        top.grid(alpha=0.3)
        if geometry is None:
            _panel_note(top, ["feet and polygons not drawn: the robot model is not available"])

        _shade_phases(margin_ax, runs)
        com_cm = 100.0 * frames["com_margin_m"].to_numpy(dtype=float)
        zmp_cm = (100.0 * frames["zmp_margin_m"].to_numpy(dtype=float) if has_zmp
                  else np.full_like(com_cm, np.nan))
        finite = np.r_[com_cm, zmp_cm]
        finite = finite[np.isfinite(finite)]
        floor = max(_MARGIN_FLOOR_CM, math.floor(float(finite.min())) - 0.5) if finite.size \
            else _MARGIN_FLOOR_CM
        ceiling = math.ceil(float(finite.max())) + 0.5 if finite.size else 5.0
        margin_ax.plot(time_s, com_cm, color="#333333", linewidth=1.3,
                       label="COM projection")
        margin_ax.plot(time_s, zmp_cm, color="#7B3294", linewidth=0.9,
                       marker="." if len(frames) <= 1000 else None, markersize=3,
                       label="ZMP (cart-table model)")
        _mark_below(margin_ax, time_s, zmp_cm, floor, "#7B3294")
        margin_ax.axhline(0.0, color="#C00000", linewidth=1.0, label="polygon edge")
        if safety_margin_m is not None:
            margin_ax.axhline(100.0 * safety_margin_m, color="#C00000", linewidth=0.8,
                              linestyle="--", label="safety margin d_s")
        notes = []
        if (zmp_cm < floor).any():
            notes.append(_below_note("ZMP", zmp_cm, floor, "{:g} cm", "{:.1f} cm"))
        walking = modes == "walking"
        if walking.any():
            notes.append("no ZMP while walking (the walk is kinematic)")
        _panel_note(margin_ax, notes)
        margin_ax.set_ylim(floor, ceiling)
        margin_ax.set_xlabel("time (s)")
        margin_ax.set_ylabel("distance inside the support polygon (cm)")
        margin_ax.set_title("Distance to the polygon's edge (> 0 inside)", loc="left",
                            fontsize="medium")
        margin_ax.grid(alpha=0.3)
        from matplotlib.lines import Line2D

        handles = margin_ax.get_legend_handles_labels()[0]
        handles += [Line2D([], [], color="0.5", linewidth=1.6, label="COM track (top view)"),
                    Line2D([], [], color="0.5", marker="o", linestyle="none", markersize=3,
                           label="ZMP (top view)")]
        _figure_legend(fig, handles + _phase_handles(runs))
        fig.suptitle("Balance: support polygon, centre of mass and zero-moment point "
                     "(track colours: mode)", fontsize="large")
        return _save_figure(fig, path)


# --------------------------------------------------------------------------------------------
# Markdown
# --------------------------------------------------------------------------------------------

def _fmt(value: Any, kind: str = "g") -> str:
    """Deterministic text of a number: ``e`` errors (as in Table 1), ``f`` indices, ``g`` other."""
    if value is None:
        return "n/a"
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        if not math.isfinite(value):
            return "n/a"
        return {"e": f"{value:.4e}", "f": f"{value:.4f}"}.get(kind, f"{value:.6g}")
    return str(value).replace("|", "\\|")


def _md_table(header: Sequence[str], rows: Iterable[Sequence[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return lines


def _settings_rows(settings: Mapping[str, Any]) -> list[tuple[str, str, str]]:
    rows = []
    for section in sorted(settings):
        values = settings[section]
        if isinstance(values, Mapping):
            rows += [(section, key, _fmt(values[key])) for key in sorted(values)]
        else:
            rows.append(("", section, _fmt(values)))
    return rows


def _animation_markdown(frames: pd.DataFrame, note: str | None) -> list[str]:
    """The animation's section: the GIF (or why there is none) and the lowest-WBF frames."""
    from .animation import ANIMATION_FILE, DEFAULT_FPS, MAX_FRAMES, lowest_wbf_frames, sample_frames

    lines = [f"### {ANIMATION_CAPTION}", ""]
    time_s = frames["time_s"].to_numpy(dtype=float)
    wbf = frames["wbf"].to_numpy(dtype=float)
    usable = frames["evaluated"].to_numpy(dtype=bool) if "evaluated" in frames else None
    marked = lowest_wbf_frames(time_s, wbf, usable=usable)
    if note is None:
        indices, speed = sample_frames(time_s, DEFAULT_FPS, MAX_FRAMES, marked)
        pace = ("in real time" if abs(speed - 1.0) < 0.05
                else f"{_fmt(float(speed))} times faster than real time")
        lines += [f"![{ANIMATION_CAPTION}]({ANIMATION_FILE})", "",
                  "Left, the Kinect skeleton in the human base frame of the first frame (paper "
                  "3.5); right, the robot from forward kinematics of each frame's configuration, "
                  "its support polygon (green), centre of mass (red dot, drop line to its ground "
                  "projection) and zero-moment point (purple diamond); below, the WBF with the "
                  "frames of lowest WBF numbered. "
                  f"{len(indices)} of {len(frames)} frames, "
                  f"{_fmt(DEFAULT_FPS)} per second of playback, {pace}; the GIF pauses on the "
                  "numbered frames.", ""]
    else:
        lines += [f"No animation: {note}.", ""]
    if marked.size:
        links = [link for link in _LINK_LABEL if f"wbf_{link}" in frames.columns]
        lines += ["Frames where the robot's posture departs most from the human's (lowest WBF, "
                  "at least 1 s apart):", ""]
        rows = []
        for rank, i in enumerate(marked, start=1):
            row = frames.iloc[int(i)]
            worst = "n/a"
            if links:
                values = np.array([row[f"wbf_{link}"] for link in links], dtype=float)
                if np.isfinite(values).any():
                    k = int(np.nanargmin(values))
                    worst = f"{_LINK_LABEL[links[k]]} ({_fmt(float(values[k]), 'f')})"
            rows.append((str(rank), _fmt(float(row["time_s"]), "f"), _fmt(int(row["frame"])),
                         PHASE_LABEL.get(str(row["mode"]), str(row["mode"])),
                         _fmt(float(row["wbf"]), "f"), _fmt(float(row["llf"]), "f"), worst))
        lines += _md_table(("#", "time (s)", "frame", "phase", "WBF", "LLF",
                            "link of lowest WBF"), rows) + [""]
    return lines


def _zmp_markdown(summary: Mapping[str, Any]) -> list[str]:
    """The ZMP section: how far a real robot moving like the simulated one would be from
    dynamic balance (the summary's ``zmp_*`` figures); nothing for runs without them."""
    if "zmp_frames" not in summary:
        return []
    lines = ["## Dynamic balance: the zero-moment point", "",
             "The balancer is quasi-static, as in the paper: it keeps the centre of mass over "
             "the support polygon and ignores inertia. The zero-moment point of the cart-table "
             "model, zmp = com_xy - (com_z / g) com_acc_xy with the COM acceleration from the "
             "frame times (central differences; walking frames excluded), says how far a real "
             "robot making the same motion would be from balance: outside the polygon it would "
             "tip over an edge of its feet. Columns `zmp_x_m`, `zmp_y_m`, `zmp_margin_m` of "
             "`frames.parquet`; the figure above shows them.", ""]
    figures = [("frames with a ZMP", "zmp_frames", "g"),
               ("frames with the ZMP outside the support polygon",
                "zmp_outside_support_frames", "g"),
               ("episodes (runs of such frames)", "zmp_outside_support_episodes", "g"),
               ("farthest outside (m)", "max_zmp_outside_m", "e"),
               ("at time (s)", "max_zmp_outside_time_s", "f"),
               ("minimum ZMP margin (m)", "min_zmp_margin_m", "e")]
    lines += _md_table(("figure", "value"), [(label, _fmt(summary.get(key), kind))
                                             for label, key, kind in figures]) + [""]
    return lines


def report_markdown(frames: pd.DataFrame, summary: Mapping[str, Any],
                    joint_errors: pd.DataFrame | None = None,
                    animation_note: str | None = ANIMATION_NOT_WRITTEN) -> str:
    """The text of ``report.md``: a pure function of the frames table and the summary.

    ``animation_note`` is None when ``animation.gif`` was written beside it, else why not.
    """
    roles = run_roles(summary)
    joint_errors = joint_error_table(frames, roles) if joint_errors is None else joint_errors
    versions = summary.get("versions") or {}
    title = summary.get("session") or "run"
    lines = [f"# imitate-eval run report: {_fmt(title)}", ""]
    lines += ["Built from `frames.parquet` and `summary.json` of this run directory; "
              "`imitate-eval report RUN_DIR` rebuilds it.", ""]

    tool_rows = [("imitate_eval", _fmt(versions.get("imitate_eval"))),
                 ("numpy", _fmt(versions.get("numpy"))),
                 ("pinocchio", _fmt(versions.get("pinocchio")))]
    tool_rows += [(name, _fmt(versions[name])) for name in sorted(versions)
                  if name not in ("imitate_eval", "numpy", "pinocchio")]
    tool_rows += [("robot", _fmt(summary.get("robot"))),
                  ("session", _fmt(summary.get("session"))),
                  ("mapping variant", _fmt(summary.get("variant")))]
    lines += _md_table(("item", "value"), tool_rows) + [""]

    lines += ["## Summary", ""]
    figures = [("frames", "frames", "g"), ("valid frames", "valid_frames", "g"),
               ("evaluated frames (after the robot settled)", "evaluated_frames", "g"),
               ("settling time from the initial posture (s)", "settling_time_s", "g"),
               ("frames with an ill-conditioned angle (blended)", "ill_conditioned_frames",
                "g"),
               ("frames with a target held to the jump limit", "jump_limited_frames", "g"),
               ("frames with an angle decided by an inferred Kinect point", "inferred_frames",
                "g"),
               ("mean WBF", "mean_wbf", "f"), ("min WBF", "min_wbf", "f"),
               ("mean LLF", "mean_llf", "f"), ("min LLF", "min_llf", "f"),
               ("balancer steps with the COM outside the support polygon",
                "com_outside_support_steps", "g"),
               ("balancer steps", "balancer_steps", "g"),
               ("minimum COM margin (m)", "min_com_margin_m", "e"),
               ("walks", "walks", "g"),
               ("mean \\|target - true\\| (rad)", "truth_mean_abs_error_rad", "e"),
               ("max \\|target - true\\| (rad)", "truth_max_abs_error_rad", "e")]
    rows = [(label, _fmt(summary.get(key), kind)) for label, key, kind in figures
            if key in summary]
    inferred = summary.get("inferred_points")
    if isinstance(inferred, Mapping):
        rows.append(("Kinect points only inferred (frames)", _fmt(", ".join(
            f"{name} {count}" for name, count in inferred.items()) or "none")))
    lines += _md_table(("figure", "value"), rows)
    lines += ["", "Timings (`mapping_us_per_frame`, the paper's 0.033 ms per frame in 7.1.1) "
              "are in `summary.json`; they vary from run to run and are left out here. "
              "Every figure and table below is over the evaluated frames: those before the "
              "robot first reached the demonstrator's pose from its initial posture are left "
              "out.", ""]
    floor = summary.get("floor")
    if isinstance(floor, Mapping):
        lines += ["### Floor", ""]
        rows = [("source", _fmt(floor.get("source"))), ("found from", _fmt(floor.get("evidence")))]
        for label, key in (("sensor tilt from level (deg)", "tilt_rad"),
                           ("sensor pitch, + looking up (deg)", "pitch_rad"),
                           ("sensor roll (deg)", "roll_rad"),
                           ("angle to the legs' standing direction (deg)",
                            "posture_angle_rad")):
            value = floor.get(key)
            rows.append((label, _fmt(None if value is None else math.degrees(value))))
        lines += _md_table(("item", "value"), rows) + [""]

    lines += ["### Similarity per phase", "",
              "The paper (7.1.4) reports WBF above 0.94 and LLF above 0.98 in double support, "
              "both above 0.93 through the mode switch.", ""]
    phases = phase_similarity_table(frames)
    lines += _md_table(("phase", "frames", "mean WBF", "min WBF", "mean LLF", "min LLF"),
                       [(PHASE_LABEL[r.phase], _fmt(int(r.frames)), _fmt(r.mean_wbf, "f"),
                         _fmt(r.min_wbf, "f"), _fmt(r.mean_llf, "f"), _fmt(r.min_llf, "f"))
                        for r in phases.itertuples()]) + [""]

    lines += ["## Joint errors, robot vs human skeleton model (paper Table 1)", "",
              "Mean and maximum of |robot_J - human_J| over the evaluated frames; the phase of "
              "the maximum is D double support, S single support, \\* mode switch, W walking, "
              "at the time given. The total splits into its two causes: the robot's joint "
              "limits (|human_J - target_J|, the target being the clamped human angle: what "
              "this robot cannot do) and tracking (|target_J - robot_J|: what balance, the mode "
              "filters and the robot's speed cost). Frames where either angle is missing are "
              "skipped and counted.", ""]
    lines += _md_table(
        ("joint", "role", "mean error (rad)", "max error (rad)", "phase of max",
         "time of max (s)", "limits mean (rad)", "tracking mean (rad)", "frames compared",
         "frames skipped"),
        [(r.joint, role_of(r.joint, roles), _fmt(r.mean_abs_error_rad, "e"),
          _fmt(r.max_abs_error_rad, "e"),
          (str(r.max_phase) or "n/a").replace("*", "\\*"), _fmt(r.max_time_s, "g"),
          _fmt(r.limit_mean_abs_error_rad, "e"), _fmt(r.tracking_mean_abs_error_rad, "e"),
          _fmt(int(r.frames_compared)), _fmt(int(r.frames_skipped)))
         for r in joint_errors.itertuples()]) + [""]

    truth = truth_error_table(frames, roles)
    if len(truth):
        lines += ["## Error against the ground truth", "",
                  "The demonstrator was posed with known angles (`true_J`): mapping = "
                  "|target_J - true_J| (GA-LVVJ after clamping), robot = |robot_J - true_J|.", ""]
        owner = summary.get("truth_robot")
        if owner and owner != summary.get("robot"):
            lines += [f"The demonstrator was posed with {_fmt(owner)}'s joint angles; each is "
                      f"compared with this robot's joint that plays the same role. Where the "
                      f"two robots' axes differ, so do their angles for one pose, and that "
                      f"difference counts as error here (`imitate-eval synth --robot "
                      f"{_fmt(summary.get('robot'))}` poses a demonstrator by this robot's own "
                      f"joints).", ""]
        lines += _md_table(
            ("joint", "role", "mapping mean (rad)", "mapping max (rad)", "robot mean (rad)",
             "robot max (rad)", "frames"),
            [(r.joint, role_of(r.joint, roles), _fmt(r.mapping_mean_abs_error_rad, "e"),
              _fmt(r.mapping_max_abs_error_rad, "e"), _fmt(r.robot_mean_abs_error_rad, "e"),
              _fmt(r.robot_max_abs_error_rad, "e"), _fmt(int(r.frames_compared)))
             for r in truth.itertuples()]) + [""]

    lines += ["## Figures", ""]
    lines += _animation_markdown(frames, animation_note)
    for name, caption in FIGURES.items():
        lines += [f"### {caption}", "", f"![{caption}]({name})", ""]
    lines += _zmp_markdown(summary)

    settings = summary.get("settings") or {}
    if settings:
        lines += ["## Settings", ""]
        lines += _md_table(("section", "key", "value"), _settings_rows(settings)) + [""]
    return "\n".join(lines).rstrip("\n") + "\n"


# --------------------------------------------------------------------------------------------
# Run directory
# --------------------------------------------------------------------------------------------

def _require_run_file(path: Path) -> None:
    if not path.is_file():
        raise RunDirectoryError(f"missing {path.name}: rerun 'imitate-eval map' to create it",
                                path=path)


def read_run_parquet(path: str | Path) -> pd.DataFrame:
    """A Parquet file of a run directory; RunDirectoryError when missing or unreadable."""
    path = Path(path)
    _require_run_file(path)
    try:
        return pd.read_parquet(path)
    except Exception as exc:  # noqa: BLE001 - pyarrow raises many types for a bad file
        raise RunDirectoryError(f"cannot be read as Parquet: {exc}", path=path) from exc


def read_run(run_dir: str | Path) -> tuple[pd.DataFrame, dict[str, Any]]:
    """``frames.parquet`` and ``summary.json`` of a run, checked; RunDirectoryError otherwise."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise RunDirectoryError("not a run directory (no such folder)", path=run_dir)
    frames_path, summary_path = run_dir / FRAMES_FILE, run_dir / SUMMARY_FILE
    for path in (frames_path, summary_path):
        _require_run_file(path)
    frames = read_run_parquet(frames_path)
    try:
        summary = json.loads(summary_path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise RunDirectoryError(f"cannot be read as JSON: {exc}", path=summary_path) from exc
    if not isinstance(summary, dict):
        raise RunDirectoryError("must hold a JSON object", path=summary_path)
    missing = [c for c in REQUIRED_FRAME_COLUMNS if c not in frames.columns]
    if missing:
        raise RunDirectoryError(f"column {missing[0]!r} is missing (needed: "
                                f"{', '.join(REQUIRED_FRAME_COLUMNS)})", path=frames_path)
    try:
        phase_letters(frames["mode"])
    except RunDirectoryError as exc:
        raise RunDirectoryError(exc.message, path=frames_path) from None
    return frames, summary


def _robot_of_run(summary: Mapping[str, Any], robot) -> tuple[Any, str | None]:
    """The run's robot (the one given, or the preset of summary.json) or why there is none."""
    from .animation import load_run_robot
    from .errors import ImitateEvalError

    if robot is not None:
        return robot, None
    try:
        return load_run_robot(dict(summary)), None
    except ImitateEvalError as exc:
        return None, exc.message


#: ``report.md``'s note when the caller asked for no animation.
ANIMATION_SKIPPED = "not drawn in this run (animation turned off)"


def write_tables(run_dir: str | Path, frames: pd.DataFrame | None = None,
                 summary: Mapping[str, Any] | None = None) -> pd.DataFrame:
    """Write ``joint_errors.csv`` (Table 1) of a run directory, atomically; return the table.

    The run's tables without its figures: what golden outputs and batch runs keep. Without
    ``frames`` both they and ``summary`` (whose ``joint_roles`` order the table) are read from
    the folder.
    """
    run_dir = Path(run_dir)
    if frames is None:
        frames, summary = read_run(run_dir)
    joint_errors = joint_error_table(frames, run_roles(summary))
    write_atomic(run_dir / JOINT_ERRORS_FILE,
                 lambda tmp: joint_errors.to_csv(tmp, index=False, na_rep=""))
    return joint_errors


def write_report(run_dir: str | Path, robot=None, *, rerun: bool = False,
                 animation: bool = True) -> Path:
    """Write joint_errors.csv, the PNGs, animation.gif and report.md into ``run_dir``; return
    report.md.

    Reads only the files of the same folder (``frames.parquet``, ``summary.json``, and for the
    animation ``skeleton.parquet``); ``robot`` is the run's robot (default: the preset named in
    summary.json; a URDF run needs it given). Without the robot or the skeleton the animation is
    left out and report.md says why. With ``rerun`` the scene is also written as a Rerun
    recording (``recording.rrd``; it needs the optional rerun-sdk, the robot and the skeleton).
    ``animation=False`` skips the GIF (about 2 s per 10 s of session; batch runs may not want
    it). Every file is written atomically, so a failure leaves the previous version in place.
    """
    from .animation import (
        ANIMATION_FILE,
        SKELETON_FILE,
        polygon_kind,
        read_skeleton,
        render_animation,
        run_title,
        scene_from_run,
    )
    from .replay import replay

    run_dir = Path(run_dir)
    if rerun:
        from .rerun_export import require_rerun

        require_rerun()
    frames, summary = read_run(run_dir)
    joint_errors = write_tables(run_dir, frames, summary)
    roles = run_roles(summary)
    plot_trajectories(frames, "left", run_dir / "trajectories_left.png", roles)
    plot_trajectories(frames, "right", run_dir / "trajectories_right.png", roles)
    plot_similarity(frames, run_dir / "similarity.png")
    plot_similarity_links(frames, run_dir / "similarity_links.png")

    robot, note = _robot_of_run(summary, robot)
    geometry = None
    if robot is not None:
        try:
            geometry = replay(frames, robot, polygon_kind(summary))
        except RunDirectoryError as exc:
            note = exc.message
    balance = (summary.get("settings") or {}).get("balance") or {}
    plot_support_polygon(frames, run_dir / "support_polygon.png", geometry,
                         balance.get("safety_margin_m"))
    if note is None and not (animation or rerun):
        note = ANIMATION_SKIPPED
    if note is None:
        try:
            human = read_skeleton(run_dir / SKELETON_FILE, frames)
        except RunDirectoryError as exc:
            note = exc.one_line()
        else:
            scene = scene_from_run(frames, human, robot, polygon_kind(summary),
                                   title=run_title(summary, run_dir), geometry=geometry)
            if animation:
                render_animation(scene, run_dir / ANIMATION_FILE)
            else:
                note = ANIMATION_SKIPPED
            if rerun:
                from .rerun_export import RERUN_FILE, write_rerun

                write_rerun(scene, run_dir / RERUN_FILE)
    if rerun and note not in (None, ANIMATION_SKIPPED):
        raise RunDirectoryError(f"no Rerun recording: {note}", path=run_dir)
    return write_text_atomic(run_dir / REPORT_FILE,
                             report_markdown(frames, summary, joint_errors, note))


def rebuild_report(run_dir: str | Path, robot=None, *, rerun: bool = False) -> Path:
    """``imitate-eval report RUN_DIR``: rebuild the tables, plots, animation and report.md of a
    finished run (``robot``: see :func:`write_report`).

    Raises:
        RunDirectoryError: the folder, ``frames.parquet`` or ``summary.json`` is missing or
            unreadable, or a required column is absent.
    """
    return write_report(run_dir, robot, rerun=rerun)
