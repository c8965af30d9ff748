"""``imitate-eval compare``: every session through every mapping variant, side by side.

The paper argues (Section 3.2, last paragraphs) that its segmented torso (four local frames) beats
single-frame methods, a single torso frame (ref. 28) or a fixed world frame (refs. 13, 27), and
(Section 7.1.1) that its analytical mapping costs 0.033 ms per frame against 1.04 ms for a
numerical IK solver (ref. 21). This module measures both claims across demonstrators (Section
7.1.5 tests five body shapes): each session runs the whole pipeline once per variant, in parallel
over sessions, and the results land in ``comparison.csv``, ``comparison.md`` and two plots.

A session that cannot be read or mapped does not stop the others: its rows carry the one-line
error in ``status`` and the caller decides the exit code (the CLI exits 1 after writing
everything).
"""

from __future__ import annotations

import math
import os
import signal
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from . import pipeline
from .atomic import check_output_dir, write_atomic, write_text_atomic
from .config import Config, load_config
from .errors import ImitateEvalError
from .ingest import read_session
from .robot import load_robot
from .session import session_stem

#: ``comparison.csv`` columns, in order (cli-contract.md, "Output of compare", plus extras).
COLUMNS = (
    "session", "variant", "frames", "valid_frames", "mean_wbf", "mean_llf", "min_wbf",
    "min_llf", "mapping_us_per_frame", "truth_mean_abs_error_rad", "truth_max_abs_error_rad",
    "mean_joint_error_rad", "max_joint_error_rad", "status",
)

#: Figures read from a run's summary.json straight into a comparison row.
_SUMMARY_KEYS = ("frames", "valid_frames", "mean_wbf", "mean_llf", "min_wbf", "min_llf",
                 "mapping_us_per_frame", "truth_mean_abs_error_rad", "truth_max_abs_error_rad")

#: Columns summarised across demonstrators in comparison.md (timings stay in the CSV: they
#: change from run to run and would make the Markdown non-deterministic).
_ACROSS_COLUMNS = ("mean_wbf", "mean_llf", "min_wbf", "min_llf", "truth_mean_abs_error_rad",
                   "mean_joint_error_rad", "max_joint_error_rad")

#: Smallest error drawn on the log-scale truth plot (an exact recovery is drawn at this floor).
_ERROR_PLOT_FLOOR_RAD = 1e-9

ProgressCallback = Callable[[int, int, str, bool], None]


def parse_variants(variants: str | Sequence[str]) -> tuple[str, ...]:
    """Variant names from ``"a,b"`` or a sequence; unknown or repeated names are an error."""
    valid = pipeline.VARIANTS
    names = ([v.strip() for v in variants.split(",")] if isinstance(variants, str)
             else [str(v).strip() for v in variants])
    names = [n for n in names if n]
    if not names:
        raise ImitateEvalError(f"no mapping variant given (valid: {', '.join(valid)})")
    unknown = [n for n in names if n not in valid]
    if unknown:
        raise ImitateEvalError(f"unknown mapping variant(s) {', '.join(map(repr, unknown))} "
                               f"(valid: {', '.join(valid)})")
    if len(set(names)) != len(names):
        raise ImitateEvalError(f"mapping variant listed twice in {','.join(names)}")
    return tuple(names)


def joint_errors(frames: pd.DataFrame) -> tuple[float, float]:
    """Mean and maximum ``|robot_J - human_J|`` (rad) over frames and the joints having both.

    NaN where no joint has both columns or no value is finite.
    """
    return pipeline.angle_differences(frames, "robot_", "human_")


#: Prefix of the per-joint truth-error columns of ``comparison.csv`` (``<prefix><joint>``: mean
#: ``|target - true|`` over the evaluated frames, rad) and the column of their frame count.
JOINT_TRUTH_PREFIX = "truth_mean_abs_error_rad_"
JOINT_TRUTH_FRAMES = "truth_frames"


def truth_errors_by_joint(frames: pd.DataFrame) -> dict[str, float]:
    """Per joint with ground truth, the mean ``|target_J - true_J|`` (rad, the shorter way
    round) over the evaluated frames, as ``comparison.csv`` columns, and their frame count."""
    rows = pipeline.evaluated_mask(frames)
    out: dict[str, float] = {}
    count = 0
    for name in frames:
        if name.startswith("true_") and f"target_{name[5:]}" in frames:
            joint = name[5:]
            error = pipeline.angle_error(pipeline.column(frames, f"target_{joint}")[rows],
                                         pipeline.column(frames, name)[rows])
            error = error[np.isfinite(error)]
            out[JOINT_TRUTH_PREFIX + joint] = float(error.mean()) if error.size else math.nan
            count = max(count, int(error.size))
    if out:
        out[JOINT_TRUTH_FRAMES] = count
    return out


def joint_truth_table(table: pd.DataFrame) -> pd.DataFrame:
    """Per joint (rows) and variant (columns), the truth error pooled over the successful
    sessions: every evaluated frame of every session weighs the same (a mean over sessions
    weighted by their frame counts). Empty where no session has ground truth."""
    columns = [c for c in table.columns if c.startswith(JOINT_TRUTH_PREFIX)]
    ok = table[table["status"] == "ok"]
    if not columns or JOINT_TRUTH_FRAMES not in table:
        return pd.DataFrame()
    pooled = {}
    for variant in dict.fromkeys(table["variant"]):
        rows = ok[ok["variant"] == variant]
        weights = rows[JOINT_TRUTH_FRAMES].to_numpy(dtype=float)
        values = {}
        for column in columns:
            errors = rows[column].to_numpy(dtype=float)
            keep = np.isfinite(errors) & np.isfinite(weights) & (weights > 0)
            values[column[len(JOINT_TRUTH_PREFIX):]] = (
                float(np.sum(errors[keep] * weights[keep]) / np.sum(weights[keep]))
                if keep.any() else math.nan)
        pooled[variant] = values
    return pd.DataFrame(pooled)


def _blank_row(session: str, variant: str, status: str) -> dict[str, Any]:
    row: dict[str, Any] = {c: math.nan for c in COLUMNS}
    row.update(session=session, variant=variant, status=status)
    return row


def _error_text(exc: BaseException) -> str:
    if isinstance(exc, ImitateEvalError):
        return exc.one_line()
    # An unexpected exception is still one session's failure, not the whole comparison's; its
    # type is kept so that a bug is recognisable as one.
    return " ".join(f"internal error {type(exc).__name__}: {exc}".split())


#: Folder of ``compare --animate``'s GIFs inside the output directory.
ANIMATION_DIR = "animations"


def animation_name(session: str, variant: str) -> str:
    """File name of one session's animation with one variant (in :data:`ANIMATION_DIR`)."""
    return f"{session.replace('#', '_')}_{variant}.gif"


def compare_one_session(session_path: str | Path, variants: Sequence[str], robot: str,
                        config: Config, name: str | None = None,
                        animation_dir: Path | None = None) -> list[dict[str, Any]]:
    """Rows of ``comparison.csv`` for one session, one per variant; never raises on bad input.

    Runs in a worker process: it reads the session and loads the robot itself, so that only
    file names and the (picklable) configuration cross the process boundary. ``name`` is the
    ``session`` label (default: the file stem). With ``animation_dir``, each variant's run is
    also drawn there as an animated GIF (:func:`animation_name`).
    """
    name = session_stem(session_path) if name is None else name
    try:
        session = read_session(Path(session_path))
        robot_model = load_robot(robot)
    except Exception as exc:  # noqa: BLE001 - reported in the row, the others go on
        return [_blank_row(name, v, _error_text(exc)) for v in variants]
    rows = []
    for variant in variants:
        try:
            # Looked up on the module at call time, so a test can stand in for the pipeline.
            result = pipeline.run_pipeline(session, robot_model, config, variant=variant)
        except Exception as exc:  # noqa: BLE001 - one variant failing leaves the others
            rows.append(_blank_row(name, variant, _error_text(exc)))
            continue
        row = _blank_row(name, variant, "ok")
        for key in _SUMMARY_KEYS:
            value = result.summary.get(key)
            row[key] = math.nan if value is None else value
        row["mean_joint_error_rad"], row["max_joint_error_rad"] = joint_errors(result.frames)
        row.update(truth_errors_by_joint(result.frames))
        if animation_dir is not None:
            from .animation import write_result_animation

            try:
                write_result_animation(result, animation_dir / animation_name(name, variant))
            except Exception as exc:  # noqa: BLE001 - the row says why, the others go on
                row["status"] = f"animation failed: {_error_text(exc)}"
        rows.append(row)
    return rows


def _worker_signals() -> None:
    """Worker processes leave SIGINT to the parent (a Ctrl-C reaches the whole process group)
    and end at once on SIGTERM, so that only the parent reports an interruption, once."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


def _stop_workers(pool: ProcessPoolExecutor) -> None:
    # the processes first: shutdown() forgets them, and would wait for their sessions to end
    for process in list((getattr(pool, "_processes", None) or {}).values()):
        process.terminate()
    pool.shutdown(wait=False, cancel_futures=True)


def session_labels(paths: Sequence[Path]) -> list[str]:
    """The ``session`` column: file stems, with ``#2``, ``#3``... on repeated stems."""
    seen: dict[str, int] = {}
    labels = []
    for path in paths:
        stem = session_stem(path)
        seen[stem] = seen.get(stem, 0) + 1
        labels.append(stem if seen[stem] == 1 else f"{stem}#{seen[stem]}")
    return labels


@dataclass(frozen=True)
class ComparisonResult:
    """What :func:`compare_sessions` computed and wrote.

    Attributes:
        table: the ``comparison.csv`` rows (one per session and variant, input order).
        out_dir: the folder the files were written to.
        files: the files written, in writing order.
    """

    table: pd.DataFrame
    out_dir: Path
    files: tuple[Path, ...]

    @property
    def failures(self) -> pd.DataFrame:
        """Rows whose status is not ``ok``."""
        return self.table[self.table["status"] != "ok"]

    @property
    def n_sessions(self) -> int:
        return int(self.table["session"].nunique())

    @property
    def n_failed_sessions(self) -> int:
        return int(self.failures["session"].nunique())

    def describe(self) -> str:
        return (f"wrote {self.out_dir}: {self.n_sessions} session(s) x "
                f"{self.table['variant'].nunique()} variant(s), "
                f"{len(self.failures)} failed row(s)")


def compare_sessions(
    session_paths: Sequence[str | Path],
    variants: str | Sequence[str],
    out_dir: str | Path,
    *,
    robot: str = "nao",
    config: Config | str | Path | None = None,
    jobs: int | None = None,
    progress: ProgressCallback | None = None,
    animate: bool = False,
) -> ComparisonResult:
    """Map every session with every variant and write the comparison files into ``out_dir``.

    Args:
        session_paths: one session file per demonstrator.
        variants: names from :data:`imitate_eval.pipeline.VARIANTS`, or a comma-separated string.
        out_dir: folder for ``comparison.csv``, ``comparison.md``, ``comparison_similarity.png``
            and ``comparison_truth_error.png`` (each written atomically).
        robot: robot preset name or URDF path, loaded once per worker.
        config: a :class:`Config`, a TOML path, or None for the defaults.
        jobs: worker processes (default ``os.cpu_count()``); 1 runs in this process.
        progress: called after each session as ``progress(done, total, session, ok)``.
        animate: also write each session's animation with each variant into
            ``out_dir/animations/`` (:func:`animation_name`; about 2 s per 10 s of session).

    Returns:
        The table and the files written. Failed sessions are rows with a non-``ok`` status;
        nothing here raises for them.

    Raises:
        ImitateEvalError: unknown variants, no sessions, a bad configuration, or ``jobs < 1``.
    """
    variants = parse_variants(variants)
    paths = [Path(p) for p in session_paths]
    if not paths:
        raise ImitateEvalError("no session given to compare")
    config = config if isinstance(config, Config) else load_config(config)
    jobs = (os.cpu_count() or 1) if jobs is None else int(jobs)
    if jobs < 1:
        raise ImitateEvalError(f"--jobs must be at least 1, got {jobs}")
    jobs = min(jobs, len(paths))
    check_output_dir(Path(out_dir))  # before any session runs
    load_robot(robot)  # a bad --robot is one error now, not one per session later
    names = session_labels(paths)
    animation_dir = Path(out_dir) / ANIMATION_DIR if animate else None

    rows_by_index: dict[int, list[dict[str, Any]]] = {}

    def finished(index: int, rows: list[dict[str, Any]]) -> None:
        rows_by_index[index] = rows
        if progress is not None:
            progress(len(rows_by_index), len(paths), names[index],
                     all(r["status"] == "ok" for r in rows))

    if jobs == 1:
        for i, path in enumerate(paths):
            finished(i, compare_one_session(path, variants, robot, config, names[i],
                                            animation_dir))
    else:
        with ProcessPoolExecutor(max_workers=jobs, initializer=_worker_signals) as pool:
            try:
                futures = {pool.submit(compare_one_session, path, variants, robot, config,
                                       names[i], animation_dir): i
                           for i, path in enumerate(paths)}
                for future in as_completed(futures):
                    i = futures[future]
                    try:
                        rows = future.result()
                    except Exception as exc:  # noqa: BLE001 - e.g. a worker killed by the system
                        rows = [_blank_row(names[i], v, _error_text(exc)) for v in variants]
                    finished(i, rows)
            except BaseException:  # interrupted: the workers stop now, not after their session
                _stop_workers(pool)
                raise

    rows = [row for i in range(len(paths)) for row in rows_by_index[i]]
    extra = list(dict.fromkeys(key for row in rows for key in row if key not in COLUMNS))
    table = pd.DataFrame(rows, columns=list(COLUMNS) + extra)
    files = write_comparison(table, Path(out_dir), robot=robot, animations=animate)
    return ComparisonResult(table=table, out_dir=Path(out_dir), files=files)


# --------------------------------------------------------------------------------------------
# Writing the outputs


def across_demonstrators(table: pd.DataFrame) -> pd.DataFrame:
    """Per variant, the mean and sample standard deviation (ddof = 1) over successful sessions.

    Columns ``variant``, ``sessions`` and ``<column>_mean``, ``<column>_std`` for each of the
    similarity and error columns; std is NaN with fewer than two sessions.
    """
    ok = table[table["status"] == "ok"]
    records = []
    for variant in dict.fromkeys(table["variant"]):
        rows = ok[ok["variant"] == variant]
        record: dict[str, Any] = {"variant": variant, "sessions": len(rows)}
        for column in _ACROSS_COLUMNS:
            values = rows[column].to_numpy(dtype=float)
            values = values[np.isfinite(values)]
            record[f"{column}_mean"] = float(values.mean()) if values.size else math.nan
            record[f"{column}_std"] = float(values.std(ddof=1)) if values.size > 1 else math.nan
        records.append(record)
    return pd.DataFrame(records)


def _fmt(value: Any, kind: str) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "–"
    if kind == "int":
        return str(int(value))
    if kind == "sim":
        return f"{value:.4f}"
    if kind == "err":
        return f"{value:.3e}"
    return str(value).replace("|", "\\|")


_TABLE_FORMAT = (("session", "text"), ("variant", "text"), ("frames", "int"),
                 ("mean_wbf", "sim"), ("mean_llf", "sim"), ("min_wbf", "sim"),
                 ("min_llf", "sim"), ("truth_mean_abs_error_rad", "err"),
                 ("mean_joint_error_rad", "err"), ("max_joint_error_rad", "err"),
                 ("status", "text"))


def _markdown_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return lines


def _versions_sentence() -> str:
    """``Versions: clarabel 0.x, numpy 2.x, ....``: what a markdown report was made with."""
    versions = sorted(pipeline.versions().items())
    return "Versions: " + ", ".join(f"{k} {v}" for k, v in versions) + "."


def comparison_markdown(table: pd.DataFrame, *, robot: str, animations: bool = False) -> str:
    """The deterministic ``comparison.md``: settings, the table, the summary, the plots (and
    links to the animations of the successful rows, with ``animations``)."""
    variants = ", ".join(f"`{v}`" for v in dict.fromkeys(table["variant"]))
    lines = [
        "# Comparison of mapping variants across demonstrators",
        "",
        f"Robot `{robot}`; variants {variants}; "
        f"{table['session'].nunique()} session(s). {_versions_sentence()}",
        "",
        "Errors are in radians: `truth` is the mean |target - true| over the joints with ground "
        "truth, `joint` the mean and maximum |robot - human| over the mapped joints (human = "
        "the GA-LVVJ human model for every variant). Per-frame mapping times vary from run to "
        "run and are left to `comparison.csv` (column `mapping_us_per_frame`).",
        "",
        "## Every session and variant",
        "",
    ]
    header = ["session", "variant", "frames", "mean WBF", "mean LLF", "min WBF", "min LLF",
              "truth err", "mean joint err", "max joint err", "status"]
    body = [[_fmt(row[c], kind) for c, kind in _TABLE_FORMAT] for row in table.to_dict("records")]
    lines += _markdown_table(header, body)

    summary = across_demonstrators(table)
    lines += ["", "## Across demonstrators (mean ± sample std over successful sessions)", ""]
    header = ["variant", "sessions", "mean WBF", "mean LLF", "min WBF", "min LLF", "truth err",
              "mean joint err", "max joint err"]
    body = []
    for record in summary.to_dict("records"):
        cells = [str(record["variant"]), str(record["sessions"])]
        for column in _ACROSS_COLUMNS:
            kind = "sim" if "wbf" in column or "llf" in column else "err"
            cells.append(f"{_fmt(record[f'{column}_mean'], kind)} ± "
                         f"{_fmt(record[f'{column}_std'], kind)}")
        body.append(cells)
    lines += _markdown_table(header, body)

    lines += _joint_truth_markdown(table)

    failed = table[table["status"] != "ok"]
    if len(failed):
        lines += ["", "## Failures", ""]
        lines += [f"- `{r['session']}` / `{r['variant']}`: {r['status']}"
                  for r in failed.to_dict("records")]
    lines += ["", "## Plots", "",
              "![Mean WBF and LLF per variant and demonstrator](comparison_similarity.png)", "",
              "![Error against ground truth per variant and demonstrator]"
              "(comparison_truth_error.png)", ""]
    if animations:
        ok = table[table["status"] == "ok"]
        lines += ["## Animations", "",
                  "Demonstrator and robot side by side, one GIF per session and variant "
                  "(see the run report's animation for what is drawn).", ""]
        lines += [f"- `{r['session']}` / `{r['variant']}`: "
                  f"[{animation_name(r['session'], r['variant'])}]"
                  f"({ANIMATION_DIR}/{animation_name(r['session'], r['variant'])})"
                  for r in ok.to_dict("records")] + [""]
    return "\n".join(lines)


def _joint_truth_markdown(table: pd.DataFrame) -> list[str]:
    """The per-joint truth-error section of ``comparison.md`` (none without ground truth)."""
    pooled = joint_truth_table(table)
    if pooled.empty:
        return []
    variants = list(pooled.columns)
    lines = ["", "## Error against ground truth per joint", "",
             "Mean |target - true| (rad) over every evaluated frame of every successful session "
             "(sessions weighted by their frames); the smallest of each row in bold.", ""]
    body = []
    best_count = dict.fromkeys(variants, 0)
    for joint, values in pooled.iterrows():
        finite = values[np.isfinite(values.to_numpy(dtype=float))]
        best = finite.min() if len(finite) else math.nan
        cells = [str(joint)]
        for variant in variants:
            value = values[variant]
            text = "–" if not math.isfinite(value) else f"{value:.4f}"
            if math.isfinite(value) and f"{value:.4f}" == f"{best:.4f}":
                text = f"**{text}**"
                best_count[variant] += 1
            cells.append(text)
        body.append(cells)
    lines += _markdown_table(["joint"] + [f"`{v}`" for v in variants], body)
    lines += ["", "Joints where each variant has the smallest error (ties to 4 decimals count "
              "for each): " + ", ".join(f"`{v}` {n}" for v, n in best_count.items()) + "."]
    return lines


def _grouped(ax, table: pd.DataFrame, column: str, *, markers: bool = False,
             floor: float | None = None) -> bool:
    """``column`` per session (groups along x) and variant (bars, or markers on a log scale).

    With ``floor``, values below it are drawn at the floor as hollow downward triangles (on a
    log axis an exact 0 has no place). Returns False if no value was finite (nothing drawn).
    """
    sessions = list(dict.fromkeys(table["session"]))
    variants = list(dict.fromkeys(table["variant"]))
    width = 0.8 / max(len(variants), 1)
    x = np.arange(len(sessions))
    drawn = False
    for k, variant in enumerate(variants):
        rows = table[table["variant"] == variant].set_index("session")
        values = np.array([rows.at[s, column] if s in rows.index else math.nan
                           for s in sessions], dtype=float)
        drawn |= bool(np.isfinite(values).any())
        offset = x - 0.4 + width * (k + 0.5)
        colour = f"C{k}"
        if markers:
            below = np.isfinite(values) & (values < floor) if floor is not None else \
                np.zeros(len(values), dtype=bool)
            ax.plot(offset[~below], values[~below], "o", markersize=7, color=colour,
                    label=variant)
            if below.any():
                ax.plot(offset[below], np.full(int(below.sum()), floor), "v", markersize=8,
                        color=colour, markerfacecolor="none")
        else:
            ax.bar(offset, values, width, label=variant, color=colour)
    tilted = len(sessions) > 4
    ax.set_xticks(x, sessions, rotation=30 if tilted else 0, ha="right" if tilted else "center")
    return drawn


def _variant_legend(fig, handles: list, extra: Sequence = ()) -> None:
    """One legend row under the axes (beside the title it crowds it, on the axes it hides data)."""
    fig.legend(handles=list(handles) + list(extra), loc="outside lower center",
               ncols=len(handles) + len(extra), fontsize="small", frameon=False)


def _save_figure(fig, path: Path) -> None:
    import matplotlib.pyplot as plt

    def save(tmp: Path) -> None:
        fig.savefig(tmp, format="png", dpi=100, metadata={"Software": None})

    try:
        write_atomic(path, save)
    finally:
        plt.close(fig)


def plot_similarity(table: pd.DataFrame, path: Path) -> None:
    """``comparison_similarity.png``: mean WBF and mean LLF per variant per demonstrator."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ok = table[table["status"] == "ok"]
    fig, axes = plt.subplots(2, 1, figsize=(8, 6.4), sharex=True, layout="constrained")
    for ax, column, label in ((axes[0], "mean_wbf", "mean WBF"),
                              (axes[1], "mean_llf", "mean LLF")):
        _grouped(ax, ok if len(ok) else table, column)
        ax.set_ylabel(label)
        finite = ok[column].to_numpy(dtype=float) if len(ok) else np.array([])
        finite = finite[np.isfinite(finite)]
        # Similarities crowd near 1: start the axis just below the smallest bar.
        low = max(0.0, math.floor((finite.min() - 0.02) * 50) / 50) if finite.size else 0.0
        ax.set_ylim(low, 1.0)
        ax.grid(axis="y", alpha=0.3)
    _variant_legend(fig, axes[0].get_legend_handles_labels()[0])
    fig.suptitle("Similarity per mapping variant and demonstrator")
    _save_figure(fig, path)


#: A log axis only when the errors span at least this ratio (below it, one or no decade tick
#: would be labelled).
_LOG_AXIS_MIN_RATIO = 10.0


def use_log_axis(errors: np.ndarray) -> bool:
    """Whether errors need a log axis: they span :data:`_LOG_AXIS_MIN_RATIO` or more (errors
    below :data:`_ERROR_PLOT_FLOOR_RAD` counted at it)."""
    errors = np.asarray(errors, dtype=float)
    errors = np.maximum(errors[np.isfinite(errors)], _ERROR_PLOT_FLOOR_RAD)
    return bool(errors.size) and float(errors.max() / errors.min()) >= _LOG_AXIS_MIN_RATIO


def plot_truth_error(table: pd.DataFrame, path: Path) -> None:
    """``comparison_truth_error.png``: mean |target - true| per variant per demonstrator.

    A linear axis from 0 unless the errors span a decade or more (noise-free sessions, where a
    variant recovers the angles to 1e-12 rad): then a log axis with decade ticks, and errors
    below :data:`_ERROR_PLOT_FLOOR_RAD` drawn as hollow triangles at that floor.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D
    from matplotlib.ticker import LogLocator, NullFormatter

    ok = table[table["status"] == "ok"]
    shown = ok if len(ok) else table
    values = shown["truth_mean_abs_error_rad"].to_numpy(dtype=float)
    values = values[np.isfinite(values)]
    log_axis = use_log_axis(values)
    fig, ax = plt.subplots(figsize=(8, 4.4), layout="constrained")
    drawn = _grouped(ax, shown, "truth_mean_abs_error_rad", markers=True,
                     floor=_ERROR_PLOT_FLOOR_RAD if log_axis else None)
    if drawn:
        extra = []
        if log_axis:
            ax.set_yscale("log")
            ax.yaxis.set_major_locator(LogLocator(base=10.0, numticks=12))
            ax.yaxis.set_minor_formatter(NullFormatter())
            if (values < _ERROR_PLOT_FLOOR_RAD).any():
                extra.append(Line2D([], [], marker="v", color="0.3", markerfacecolor="none",
                                    linestyle="none", markersize=8,
                                    label=f"below {_ERROR_PLOT_FLOOR_RAD:g} rad (drawn there)"))
        else:
            ax.set_ylim(0.0, 1.1 * float(values.max()) if values.max() > 0 else 1.0)
        _variant_legend(fig, ax.get_legend_handles_labels()[0], extra)
    else:
        ax.text(0.5, 0.5, "no session has ground truth (true_J columns)", ha="center",
                va="center", transform=ax.transAxes)
    ax.set_ylabel("mean |target - true| (rad)")
    ax.set_title("Error against ground truth per mapping variant and demonstrator")
    ax.grid(axis="y", which="major", alpha=0.3)
    _save_figure(fig, path)


def write_comparison(table: pd.DataFrame, out_dir: Path, *, robot: str,
                     animations: bool = False) -> tuple[Path, ...]:
    """Write the four comparison files into ``out_dir``, each atomically; return their paths
    (``animations``: comparison.md links the animations written beside them)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    csv_path = write_atomic(out_dir / "comparison.csv",
                            lambda tmp: table.to_csv(tmp, index=False, na_rep=""))
    similarity_path = out_dir / "comparison_similarity.png"
    plot_similarity(table, similarity_path)
    truth_path = out_dir / "comparison_truth_error.png"
    plot_truth_error(table, truth_path)
    md_path = write_text_atomic(out_dir / "comparison.md",
                                comparison_markdown(table, robot=robot,
                                                    animations=animations))
    return (csv_path, md_path, similarity_path, truth_path)
