"""``imitate-eval map`` end to end: session -> mapping -> modes -> simulation -> similarity.

Every stage is a pure function of arrays in its own module; this module only wires them together,
builds the ``frames.parquet`` table and ``summary.json`` of the command-line contract, and writes
the run directory atomically (built in a temporary folder, renamed into place when complete).
"""

from __future__ import annotations

import functools
import json
import math
import platform
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from . import __version__
from .atomic import atomic_directory
from .config import Config, EvaluationConfig, load_config
from .errors import ImitateEvalError, RunDirectoryError, SessionInputError
from .floor import Floor, find_floor, level_session
from .session import Session, session_stem

if TYPE_CHECKING:
    from .mapping import MappingResult
    from .modes import ModePlan
    from .robot import Robot
    from .similarity import SimilarityResult
    from .simulate import SimulationResult

#: A frames table, or its columns as arrays (:attr:`RunResult.columns`): the functions below
#: that take one read either alike (``name in frames``, ``frames[name]``, iterating the names).
FrameColumns = pd.DataFrame | Mapping[str, np.ndarray]

#: Mapping variants by name (the compare command's ``--variants``).
VARIANTS = ("galvvj", "single-torso", "world-frame", "ik", "peer")
_TORSO_OF_VARIANT = {"galvvj": "segmented", "single-torso": "single", "world-frame": "world"}

#: summary.json keys that are wall-clock timings (golden comparisons ignore them).
TIMING_KEYS = ("mapping_us_per_frame", "balance_mean_step_us")


def map_targets(session: Session, robot: Robot, config: Config,
                variant: str = "galvvj") -> MappingResult:
    """The joint targets of one mapping variant (a :class:`~imitate_eval.mapping.MappingResult`)."""
    if variant == "ik":
        from .ik import map_session_ik

        return map_session_ik(session, robot, config)
    if variant == "peer":
        from .peer import map_session_peer

        return map_session_peer(session, robot, config)
    if variant not in _TORSO_OF_VARIANT:
        raise ImitateEvalError(f"unknown mapping variant {variant!r} "
                               f"(known: {', '.join(VARIANTS)})")
    from .mapping import map_session

    return map_session(session, robot, config, torso=_TORSO_OF_VARIANT[variant])


@dataclass(frozen=True)
class RunResult:
    """Everything one ``map`` run computed, in memory.

    ``frames`` is the frames table; given as None (what :func:`run_pipeline` does) it is built
    from ``columns`` when first read: a batch row needs only the columns, and a DataFrame of
    some 170 columns costs about 5 ms of a 3-s session's budget.
    """

    session: Session
    robot: Robot
    config: Config
    variant: str
    mapping: MappingResult
    plan: ModePlan
    simulation: SimulationResult
    similarity: SimilarityResult
    _frames: pd.DataFrame | None
    summary: dict[str, Any]
    floor: Floor | None = None
    levelled: Session | None = None   # the session in the floor's levelled frame
    #: ``frames``' columns as numpy arrays, in its order (what the figures are computed from:
    #: pandas spends some 50 us on every column it hands out, a dict a few nanoseconds).
    columns: Mapping[str, np.ndarray] | None = None

    @property
    def frames(self) -> pd.DataFrame:
        """The frames table (``frames.parquet``), built from ``columns`` on first use."""
        if self._frames is None:
            object.__setattr__(self, "_frames", pd.DataFrame(self.columns))
        return self._frames


def run_pipeline(session: Session, robot: Robot, config: Config | None = None, *,
                 variant: str = "galvvj") -> RunResult:
    """Run every stage on one session; nothing is written."""
    from .mapping import AngleRules
    from .modes import plan_modes
    from .similarity import evaluate_similarity
    from .simulate import simulate

    config = Config() if config is None else config
    # Every stage works in the floor's levelled frame (+y up, y above the floor): GA-LVVJ is
    # rotation invariant, while foot heights, the horizontal plane of the locomotion mapping
    # and the human base frame need the real vertical (floor.py).
    floor = find_floor(session, config.floor)
    levelled = level_session(session, floor)
    mapping = map_targets(levelled, robot, config, variant)
    require_mappable_frames(session, mapping)
    plan = plan_modes(levelled, config)
    simulation = simulate(robot, mapping, plan, config.balance, frame_times=session.time_s,
                          frame_numbers=session.frame)
    similarity = evaluate_similarity(robot, simulation.q, levelled.points_m,
                                     AngleRules.from_config(config.mapping))
    # The frames table's columns as arrays first; every figure is taken from them, and the
    # DataFrame only when asked for (RunResult.frames): a batch row does without.
    truth, truth_owner = robot_truth(session, robot)
    columns = frame_columns(session, mapping, plan, simulation, similarity, truth)
    columns["evaluated"] = evaluated_frames(columns, config.evaluation)
    columns.update(robot_dynamics_columns(columns, robot, config, simulation.q,
                                          sole_poses=similarity.sole_poses))
    summary = summarize(session, robot, config, variant, mapping, simulation, columns)
    summary["floor"] = floor.describe()
    summary["joint_roles"] = joint_roles(robot, mapping.joint_names)
    if session.truth_rad:
        summary["truth_robot"] = truth_owner
    return RunResult(session, robot, config, variant, mapping, plan, simulation, similarity,
                     None, summary, floor, levelled, columns)


def require_mappable_frames(session: Session, mapping: MappingResult) -> None:
    """Raise :class:`SessionInputError` when no frame of ``session`` could be mapped.

    A frame is mapped (``mapping.valid``) when every point the mapping needs is present and no
    angle it decides is degenerate. Without one such frame every robot angle would be the held
    initial posture, and a run of it would measure nothing.
    """
    valid = np.asarray(mapping.valid, dtype=bool)
    if valid.size and valid.any():
        return
    tracked = np.asarray(session.tracked)
    seen = int(tracked.any(axis=0).sum()) if tracked.size else 0
    raise SessionInputError(f"no frame can be mapped: in each of the {session.n_frames} frames a "
                            f"point (or face angle) the mapping needs is missing (untracked or "
                            f"NaN) or the points leave an angle undefined (collinear, "
                            f"coincident); {seen} of 25 joints are tracked in some frame",
                            path=session.source)


def robot_roles(robot) -> dict[str, str]:
    """Role -> joint of a robot (a duck-typed robot without roles: its canonical joints)."""
    roles = getattr(robot, "roles", None)
    if roles is None:
        roles = {c: joint for c, (joint, _, _) in getattr(robot, "canonical", {}).items()}
    return dict(roles)


def joint_roles(robot, joints) -> dict[str, str]:
    """``summary.json``'s ``joint_roles``: each driven joint -> the role it plays, for the joints
    whose role is not their own name (none on NAO, whose names are the roles)."""
    role_of = {joint: role for role, joint in robot_roles(robot).items()}
    return {joint: role_of[joint] for joint in joints
            if joint in role_of and role_of[joint] != joint}


def robot_truth(session: Session, robot) -> tuple[dict[str, np.ndarray], str | None]:
    """The session's ground truth named after the robot's joints (matched by role when it was
    posed for another robot), and the robot it was posed for
    (:func:`~imitate_eval.robot_description.truth_in_robot_joints`)."""
    from .robot_description import truth_in_robot_joints

    return truth_in_robot_joints(session.truth_rad, str(getattr(robot, "name", "robot")),
                                 robot_roles(robot))


def frames_table(session: Session, mapping: MappingResult, plan: ModePlan,
                 simulation: SimulationResult, similarity: SimilarityResult,
                 truth: dict[str, np.ndarray] | None = None) -> pd.DataFrame:
    """The ``frames.parquet`` table: one row per input frame, in input order (without the
    ``evaluated`` flags and the robot's dynamics, which :func:`run_pipeline` adds; ``truth``: the
    ground truth in the robot's joint names, default the session's own)."""
    return pd.DataFrame(frame_columns(session, mapping, plan, simulation, similarity, truth))


def frame_columns(session: Session, mapping: MappingResult, plan: ModePlan,
                  simulation: SimulationResult, similarity: SimilarityResult,
                  truth: dict[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
    """The columns of :func:`frames_table`, in its order, as arrays."""
    columns: dict[str, Any] = {
        "frame": session.frame,
        "time_s": session.time_s,
        "mode": np.asarray(simulation.mode, dtype=object),
        "support": np.asarray(simulation.support, dtype=object),
        "valid": np.asarray(mapping.valid, dtype=bool),
    }
    robot_index = {name: i for i, name in enumerate(simulation.joint_names)}
    for j, name in enumerate(mapping.joint_names):
        columns[f"target_{name}"] = mapping.target_rad[:, j]
        if name in robot_index:
            columns[f"robot_{name}"] = simulation.robot_rad[:, robot_index[name]]
        columns[f"human_{name}"] = mapping.human_rad[:, j]
    for name, values in (session.truth_rad if truth is None else truth).items():
        columns[f"true_{name}"] = values
    columns.update(similarity.columns())
    for axis, values in zip("xyz", np.asarray(simulation.com_m).T, strict=True):
        columns[f"com_{axis}_m"] = values
    columns["com_margin_m"] = simulation.com_margin_m
    columns["base_x"] = simulation.base_x_m
    columns["base_y"] = simulation.base_y_m
    columns["base_yaw"] = simulation.base_yaw_rad
    n = session.n_frames
    for name, flags in (("ill_conditioned", mapping.ill_conditioned),
                        ("jump_limited", mapping.jump_limited)):
        columns[name] = (np.zeros(n, dtype=bool) if flags is None
                         else np.asarray(flags, dtype=bool).any(axis=1))
    columns["leg_imitation"] = np.asarray(plan.leg_imitation, dtype=bool)
    columns["requested_support"] = np.asarray(plan.requested_support, dtype=object)
    columns["foot_height_diff_m"] = plan.foot_height_diff_m
    columns.update(walk_command_columns(session.frame, plan.walk_commands))
    columns.update(simulation.fallback_columns())
    return columns


def with_robot_dynamics(frames: pd.DataFrame, robot, config: Config,
                        q_batch: np.ndarray) -> pd.DataFrame:
    """``frames`` with each frame's floating base (``replay.BASE_POSE_COLUMNS``, from which
    ``report`` redraws the robot) and the ZMP columns (``zmp.ZMP_COLUMNS``) appended."""
    return frames.assign(**robot_dynamics_columns(frames, robot, config, q_batch))


def robot_dynamics_columns(frames: FrameColumns, robot, config: Config,
                           q_batch: np.ndarray, sole_poses=None) -> dict[str, np.ndarray]:
    """The columns :func:`with_robot_dynamics` appends, of a frames table or its columns
    (``sole_poses``: the soles' poses at ``q_batch`` when at hand, ``SimilarityResult``'s)."""
    from .replay import base_pose_columns
    from .zmp import run_zmp_columns

    return {**base_pose_columns(q_batch),
            **run_zmp_columns(frames, robot, config.balance.support_polygon, q_batch,
                              sole_poses)}


def walk_command_columns(frame: np.ndarray, commands: pd.DataFrame) -> dict[str, np.ndarray]:
    """The locomotion commands, on the rows of the frames that issued them.

    ``walk_command`` is the command's index (-1 on other rows); ``walk_dx_m``, ``walk_dy_m``
    (robot base frame, x forward, y left) and ``walk_dyaw_rad`` (counter-clockwise) are NaN on
    rows that issued none.
    """
    index = np.full(len(frame), -1, dtype=np.int64)
    rows = np.searchsorted(frame, commands["frame"].to_numpy())
    index[rows] = np.arange(len(commands))
    issued = index >= 0
    columns = {"walk_command": index}
    for name in ("dx_m", "dy_m", "dyaw_rad"):
        values = np.full(len(frame), np.nan)
        values[issued] = commands[name].to_numpy()[index[issued]]
        columns[f"walk_{name}"] = values
    return columns


#: Upper-body joints (by name) whose tracking decides when the robot has settled.
_SETTLING_JOINT_KEYS = ("Shoulder", "Elbow", "Wrist", "Head")


def angle_error(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``|a - b|`` of angles, the shorter way round (at most pi); NaN stays NaN."""
    d = np.asarray(a, dtype=float) - np.asarray(b, dtype=float)
    return np.abs(d - 2.0 * np.pi * np.round(d / (2.0 * np.pi)))


def column(frames: FrameColumns, name: str, dtype=float) -> np.ndarray:
    """One column of a frames table (or of its columns) as an array of ``dtype``."""
    return np.asarray(frames[name], dtype=dtype)


def n_rows(frames: FrameColumns) -> int:
    """The number of frames of a frames table (or of its columns)."""
    if isinstance(frames, pd.DataFrame):
        return len(frames)
    return len(next(iter(frames.values()), ()))


def evaluated_mask(frames: FrameColumns) -> np.ndarray:
    """``(n,)`` bool: the ``evaluated`` column, or every frame of a table without one."""
    if "evaluated" not in frames:
        return np.ones(n_rows(frames), dtype=bool)
    return column(frames, "evaluated", bool)


def evaluated_frames(frames: FrameColumns, evaluation: EvaluationConfig) -> np.ndarray:
    """``(n,)`` bool: the frames that measure the imitation (the ``evaluated`` column).

    The robot starts in its initial posture (paper 3.2), not the demonstrator's first pose; the
    frames until it gets there measure how fast it does, not how well it imitates. It has got
    there once every driven arm and head joint has come within
    ``evaluation.settle_tolerance_rad`` of its target (each at its own frame: with Kinect noise
    on the targets they are seldom all that close at once). Evaluation starts at the last of
    those frames, or ``evaluation.max_settle_s`` after the first frame if that is earlier.
    """
    n = n_rows(frames)
    if n == 0:
        return np.zeros(0, dtype=bool)
    joints = [c[len("robot_"):] for c in frames if c.startswith("robot_")
              and f"target_{c[len('robot_'):]}" in frames
              and any(key in c for key in _SETTLING_JOINT_KEYS)]
    time_s = column(frames, "time_s")
    limit = int(np.searchsorted(time_s, time_s[0] + evaluation.max_settle_s - 1e-12))
    start = min(limit, n - 1) if n else 0
    if joints:
        error = angle_error(_columns(frames, [f"robot_{j}" for j in joints]),
                            _columns(frames, [f"target_{j}" for j in joints]))
        with np.errstate(invalid="ignore"):
            close = error <= evaluation.settle_tolerance_rad
        reached = close.any(axis=0)
        if reached.all():
            start = min(start, int(np.argmax(close, axis=0).max()))
    else:
        start = 0
    out = np.zeros(n, dtype=bool)
    out[start:] = True
    return out


def _columns(frames: FrameColumns, names: list[str],
             rows: np.ndarray | None = None) -> np.ndarray:
    """``(n, len(names))`` float columns of a frames table, of the ``rows`` (mask) if given."""
    stacked = np.column_stack([column(frames, name) for name in names])
    return stacked if rows is None else stacked[rows]


def evaluated_rows(frames: pd.DataFrame) -> pd.DataFrame:
    """The evaluated frames of a frames table (all frames of a table without the column)."""
    if "evaluated" not in frames:
        return frames
    return frames[frames["evaluated"].to_numpy(dtype=bool)]


def angle_differences(frames: FrameColumns, prefix: str, other: str) -> tuple[float, float]:
    """Mean and maximum ``|<prefix>J - <other>J|`` (rad, :func:`angle_error`) over the evaluated
    frames and the joints J that have both columns; NaN where none has both or no difference
    is finite."""
    rows = evaluated_mask(frames)
    joints = [c[len(other):] for c in frames
              if c.startswith(other) and f"{prefix}{c[len(other):]}" in frames]
    if not joints:
        return math.nan, math.nan
    diffs = angle_error(_columns(frames, [f"{prefix}{j}" for j in joints], rows),
                        _columns(frames, [f"{other}{j}" for j in joints], rows))
    diffs = diffs[np.isfinite(diffs)]
    if diffs.size == 0:
        return math.nan, math.nan
    return float(diffs.mean()), float(diffs.max())


def truth_errors(frames: FrameColumns) -> tuple[float, float]:
    """Mean and maximum |target_J - true_J| over the joints that have ground truth (NaN if none)."""
    return angle_differences(frames, "target_", "true_")


def versions() -> dict[str, str]:
    """The versions of the tool and of its main libraries (a copy: summary.json's)."""
    return dict(_versions())


@functools.cache
def _versions() -> dict[str, str]:
    # Once per process: matplotlib works its version out on every read (~0.3 ms a session).
    import clarabel
    import matplotlib
    import pinocchio

    return {"imitate_eval": __version__, "python": platform.python_version(),
            "numpy": np.__version__, "pandas": pd.__version__,
            "pinocchio": pinocchio.__version__, "clarabel": clarabel.__version__,
            "matplotlib": matplotlib.__version__}


def _finite_or_none(value: float) -> float | None:
    return None if value is None or not math.isfinite(value) else float(value)


def inferred_points(session: Session) -> dict[str, int]:
    """Kinect joint -> frames in which it is present but only inferred (state 1: by the sensor,
    or estimated by the importer, as ExerciseCheck's SpineShoulder); joints never inferred are
    left out."""
    from .skeleton import KINECT_JOINTS

    counts = np.count_nonzero(session.inferred & session.tracked, axis=0)
    return {name: int(c) for name, c in zip(KINECT_JOINTS, counts, strict=True) if c}


def summarize(session: Session, robot: Robot, config: Config, variant: str,
              mapping: MappingResult, simulation: SimulationResult,
              frames: FrameColumns) -> dict[str, Any]:
    """The ``summary.json`` figures of the contract, plus settings and versions (``frames``:
    the frames table or its columns)."""
    from .zmp import zmp_summary

    truth_mean, truth_max = truth_errors(frames)
    n_steps = int(simulation.n_steps)
    judged = evaluated_mask(frames)
    settled = (int(np.argmax(judged)) if "evaluated" in frames and judged.any()
               else n_rows(frames))
    time_s = np.asarray(session.time_s, dtype=float)

    def stat(name: str, reduce) -> float | None:
        values = column(frames, name)[judged]
        values = values[np.isfinite(values)]
        return _finite_or_none(float(reduce(values))) if values.size else None

    modes, counts = np.unique(column(frames, "mode", object).astype(str), return_counts=True)

    return {
        "session": session.source.name,
        "variant": variant,
        "robot": robot.name,
        "frames": int(session.n_frames),
        "valid_frames": int(np.count_nonzero(mapping.valid)),
        "evaluated_frames": int(np.count_nonzero(judged)),
        "settling_frames": int(settled),
        "settling_time_s": (float(time_s[settled] - time_s[0]) if settled < len(time_s)
                            else None),
        "ill_conditioned_frames": int(np.count_nonzero(column(frames, "ill_conditioned",
                                                             bool))),
        "jump_limited_frames": int(np.count_nonzero(column(frames, "jump_limited", bool))),
        "inferred_frames": int(np.count_nonzero(mapping.inferred.any(axis=1))),
        "inferred_points": inferred_points(session),
        "duration_s": float(session.time_s[-1] - session.time_s[0]) if session.n_frames else 0.0,
        "mean_wbf": stat("wbf", np.mean),
        "mean_llf": stat("llf", np.mean),
        "min_wbf": stat("wbf", np.min),
        "min_llf": stat("llf", np.min),
        "com_outside_support_steps": int(simulation.com_outside_support_steps),
        "balancer_steps": n_steps,
        "clarabel_steps": int(simulation.clarabel_steps),
        "clarabel_share": (simulation.clarabel_steps / n_steps) if n_steps else 0.0,
        "fallbacks": simulation.fallbacks.to_dict(),
        "min_com_margin_m": _finite_or_none(float(np.nanmin(simulation.com_margin_m))),
        "walks": int(np.count_nonzero(column(frames, "walk_command", np.int64) >= 0)),
        **zmp_summary(frames),
        "frames_by_mode": {str(m): int(c) for m, c in zip(modes, counts, strict=True)},
        "truth_mean_abs_error_rad": _finite_or_none(truth_mean),
        "truth_max_abs_error_rad": _finite_or_none(truth_max),
        "mapping_us_per_frame": float(mapping.mapping_us_per_frame),
        "balance_mean_step_us": float(simulation.mean_step_us),
        "settings": config.to_dict(),
        "versions": versions(),
    }


#: Files a ``map`` run directory may hold; an existing ``--out`` with anything else is refused.
RUN_FILES = ("frames.parquet", "summary.json", "joint_errors.csv", "report.md",
             "trajectories_left.png", "trajectories_right.png", "similarity.png",
             "similarity_links.png", "support_polygon.png", "skeleton.parquet", "animation.gif",
             "recording.rrd")


#: Bytes a run directory needs, about: the five plots, report and animation.gif, plus
#: frames.parquet and skeleton.parquet per frame (measured on the shipped synthetic sessions:
#: 0.75 MB of plots; a GIF of at most animation.MAX_FRAMES pictures at 2-9 kB each, so at
#: most about 2.6 MB; 2.0-2.1 kB per frame of the two tables; margins added).
RUN_BASE_BYTES = 4_000_000
RUN_BYTES_PER_FRAME = 3_000


def run_bytes_estimate(n_frames: int) -> int:
    return RUN_BASE_BYTES + RUN_BYTES_PER_FRAME * int(n_frames)


def check_run_destination(run_dir: Path, n_frames: int = 0) -> Path:
    """The resolved run directory, if writing it replaces nothing but an earlier run.

    Also checked here, before any work: ``--out`` is no file and lies under none, it is not the
    current folder (or one holding it), the folder above it is writable and has room for a run
    of ``n_frames`` frames (:func:`imitate_eval.atomic.check_output_dir`). Temporaries that a
    killed run left behind (:func:`imitate_eval.atomic.is_stale_temporary`) do not count as
    foreign: they go with the folder.
    """
    from .atomic import check_output_dir, is_stale_temporary

    given = run_dir
    run_dir = check_output_dir(run_dir, replaces=True, need_bytes=run_bytes_estimate(n_frames))
    if run_dir.is_dir():
        try:
            entries = list(run_dir.iterdir())
        except OSError as exc:
            raise RunDirectoryError(f"--out cannot be listed ({exc.strerror})",
                                    path=given) from None
        foreign = sorted(p.name for p in entries
                         if p.name not in RUN_FILES and not is_stale_temporary(p))
        if foreign:
            shown = ", ".join(foreign[:3]) + (", ..." if len(foreign) > 3 else "")
            raise RunDirectoryError(f"--out is a folder that is not a run directory (it holds "
                                    f"{shown}); a run replaces its folder as a whole, so choose "
                                    "an empty or new folder", path=run_dir)
    return run_dir


def write_run(result: RunResult, run_dir: str | Path, *, rerun: bool = False,
              animation: bool = True, figures: bool = True) -> Path:
    """Write the whole run directory atomically: frames, summary, joint errors, plots, report
    (and with ``rerun`` the Rerun recording, ``recording.rrd``; ``animation=False`` leaves out
    ``animation.gif``, e.g. in a batch of many sessions; ``figures=False`` writes the tables
    only: frames.parquet, skeleton.parquet, summary.json and joint_errors.csv, no plot and no
    report.md, which ``imitate-eval report`` can add later).

    The directory is built aside and renamed into place, replacing an earlier run there; a
    folder holding anything else is refused (:func:`check_run_destination`).
    """
    from .animation import SKELETON_FILE, skeleton_table
    from .report import write_report, write_tables

    run_dir = check_run_destination(Path(run_dir))
    session = result.session
    with atomic_directory(run_dir) as tmp:
        result.frames.to_parquet(tmp / "frames.parquet", index=False)
        # the levelled points: the human base frame's vertical is the floor's (floor.py)
        points = (result.levelled if result.levelled is not None else session).points_m
        skeleton_table(session.frame, session.time_s, points).to_parquet(
            tmp / SKELETON_FILE, index=False)
        (tmp / "summary.json").write_text(json.dumps(result.summary, indent=2, sort_keys=True)
                                          + "\n", encoding="utf-8")
        if not figures:
            write_tables(tmp)
        else:
            write_report(tmp, robot=result.robot, animation=animation)
        if rerun:
            from .animation import result_scene
            from .rerun_export import RERUN_FILE, write_rerun

            write_rerun(result_scene(result), tmp / RERUN_FILE)
    return run_dir


@dataclass(frozen=True)
class MapOutcome:
    run_dir: Path
    summary: dict[str, Any]

    def describe(self) -> str:
        s = self.summary

        def fmt(value: float | None, spec: str = ".3f") -> str:
            return "n/a" if value is None else format(value, spec)

        settling = s.get("settling_time_s")
        text = (f"wrote {self.run_dir}: {s['frames']} frames ({s['valid_frames']} valid, "
                f"{s.get('evaluated_frames', s['frames'])} evaluated"
                f"{'' if settling is None else f' after {settling:.2f} s of settling'}), "
                f"mean WBF {fmt(s['mean_wbf'])}, mean LLF {fmt(s['mean_llf'])}, "
                f"COM outside support in {s['com_outside_support_steps']} of "
                f"{s['balancer_steps']} balancer steps")
        floor = s.get("floor")
        if floor:
            text += (f", floor {floor['source']} (sensor tilt "
                     f"{math.degrees(floor['tilt_rad']):.1f} deg)")
        if s.get("truth_mean_abs_error_rad") is not None:
            text += f", mean error against ground truth {s['truth_mean_abs_error_rad']:.2e} rad"
        return text


def default_run_dir(session_path: Path) -> Path:
    return Path("reports") / session_stem(session_path)


def run_map(session_path: str | Path, *, robot: str = "nao", out: str | Path | None = None,
            config_path: str | Path | None = None, body: int | None = None,
            variant: str = "galvvj", rerun: bool = False, figures: bool = True,
            fps: float | None = None) -> MapOutcome:
    """Read, map, simulate, evaluate and write the run directory of one session (``rerun``:
    with the Rerun recording, which needs the optional rerun-sdk; ``figures=False``: the tables
    only, see :func:`write_run`; ``fps``: the frame rate of a recording without timestamps)."""
    from .ingest import read_session
    from .robot import load_robot

    if rerun:
        from .rerun_export import require_rerun

        require_rerun()   # before the work, not after it

    session_path = Path(session_path)
    run_dir = check_run_destination(default_run_dir(session_path) if out is None else Path(out))
    config = load_config(config_path)
    session = read_session(session_path, body=body, fps=fps)
    check_run_destination(run_dir, session.n_frames)  # room for this many frames
    robot_model = load_robot(robot)
    result = run_pipeline(session, robot_model, config, variant=variant)
    write_run(result, run_dir, rerun=rerun, figures=figures)
    return MapOutcome(run_dir, result.summary)
