"""``imitate-eval batch``: whole collections of sessions, one table row per session and variant.

NTU RGB+D alone holds 56,880 Kinect v2 takes of about 3 s each. At the cost of one ``map`` each
(imports, the robot model, compiled kernels, four plots and a report every time) that is days of
computing; here the per-session work is all that is left per session:

* **Warm workers.** Each worker process (or Dask worker) imports the pipeline, loads the robot and
  the compiled balancer kernels once (:func:`warm_worker`), then evaluates session after session
  (:func:`evaluate_task`). Only file names, the settings and the finished rows cross process
  boundaries.
* **Rows from the pipeline's own figures.** A row is the session's ``summary.json`` figures
  (:func:`imitate_eval.pipeline.summarize`), compare's joint error (:func:`imitate_eval.compare.
  joint_errors`) and the paper's Table 1 and the ground-truth table as columns
  (:func:`imitate_eval.report.joint_error_table`, :func:`~imitate_eval.report.truth_error_table`):
  nothing is computed a second way (:func:`result_row`).
* **Nothing optional by default.** Per-session run folders (frames.parquet; plots and report.md)
  are written only with ``--frames`` / ``--plots``.
* **Resumable.** Each row carries its key: the session file's content hash, the variant, a hash
  of the settings (robot and configuration) and the tool version. ``sessions.parquet`` is
  rewritten atomically every few seconds (and on an interruption), so a stopped run loses at most
  the sessions in flight; a rerun keeps every ``ok`` row whose key still matches and evaluates the
  rest (failed rows are tried again: a worker may have been killed).
* **Failures are rows.** A session that cannot be read or evaluated gets rows whose ``status`` is
  the one-line error; the batch goes on, and the caller decides the exit code.

``batch.md`` summarises the collection: overview per variant, distributions, Table 1 across the
sessions, groups per demonstrator and per action where the file names carry them (NTU's
``SsssCcccPpppRrrrAaaa``, or this project's synthetic ``<program>_<shape>``), failures and plots.
"""

from __future__ import annotations

import contextlib
import glob
import hashlib
import json
import math
import os
import re
import signal
import socket
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor
from concurrent.futures import wait as wait_futures
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from . import __version__, compare, pipeline
from .atomic import check_output_dir, write_atomic, write_text_atomic
from .compare import _fmt, _markdown_table, _versions_sentence
from .config import Config, load_config
from .errors import ImitateEvalError
from .session import SESSION_SUFFIXES

SESSIONS_FILE = "sessions.parquet"
MARKDOWN_FILE = "batch.md"
RUNS_DIR = "runs"
FIGURES: dict[str, str] = {
    "batch_similarity.png": "Distribution of the sessions' mean WBF and LLF",
    "batch_joint_errors.png": "Per-session mean |robot - human| of the key joints (Table 1)",
    "batch_groups.png": "Mean WBF and LLF per demonstrator and per action",
}

#: The key of a finished row: a rerun keeps an ``ok`` row only if all of these still match.
KEY_COLUMNS = ("content_hash", "variant", "settings_hash", "tool_version")
#: Columns that lead every row, in this order; figures follow, timings close it.
LEADING_COLUMNS = ("session", "variant", "status", "path", "content_hash", "file_size",
                   "file_mtime_ns", "settings_hash", "tool_version", "robot", "demonstrator",
                   "action", "setup", "camera", "replication")
#: Wall-clock columns of a row (they vary from run to run; comparisons leave them out).
TIMING_COLUMNS = (*pipeline.TIMING_KEYS, "read_ms", "pipeline_ms", "row_ms", "write_ms",
                  "session_ms", "session_cpu_ms", "worker")
#: summary.json entries that are not figures of the row (kept elsewhere or as keys).
_SUMMARY_SKIPPED = ("session", "variant", "robot", "settings", "versions", "joint_roles")

#: An interrupted run loses at most the sessions finished since the last write of
#: sessions.parquet: rewritten after at least this many seconds, and never more often than
#: keeps its writing below 1/_CHECKPOINT_SHARE of the run. Each write of the whole table costs
#: the command 0.1-0.2 s of CPU even when small (some 300 columns), time taken from the two
#: workers' cores: every 5 s that was ~3 ms a session; every 30 s, under 1 ms (and a kill -9
#: loses at most 30 s of work; Ctrl-C and SIGTERM lose nothing finished).
CHECKPOINT_MIN_S = 30.0
_CHECKPOINT_SHARE = 20.0

# NTU RGB+D file names: setup, camera, performer, replication, action (Shahroudy et al. 2016).
_NTU_NAME = re.compile(r"S(\d{3})C(\d{3})P(\d{3})R(\d{3})A(\d{3})")


# --------------------------------------------------------------------------------------------
# Inputs


def _is_session_name(name: str) -> bool:
    name = name.lower()
    return not name.startswith(".") and name.endswith(SESSION_SUFFIXES)


def _inside(path: str, folder: str | None) -> bool:
    """``path`` is ``folder`` or below it (both absolute and resolved; compared as text, which
    pathlib would do some 30 times slower over a dataset's files)."""
    return folder is not None and (path == folder or path.startswith(folder.rstrip(os.sep)
                                                                     + os.sep))


def discover_sessions(inputs: Sequence[str | Path], *,
                      exclude: str | Path | None = None) -> list[Path]:
    """The session files of ``inputs``, in a stable order, each once.

    Args:
        inputs: session files (any name: a file given by name is always tried, and a bad one
            becomes a failed row), folders (searched recursively for every suffix in
            :data:`imitate_eval.session.SESSION_SUFFIXES`; hidden files and folders skipped) or
            glob patterns (``*``, ``?``, ``[...]``, ``**`` across folders).
        exclude: a folder whose files are never inputs (the batch's own output).

    Returns:
        Absolute paths: each input's files in sorted order, inputs in the order given,
        duplicates dropped.

    Raises:
        ImitateEvalError: an input that does not exist, a pattern that matches nothing, or a
            folder without any session file (checked before any work starts).
    """
    exclude_dir = None if exclude is None else str(Path(exclude).expanduser().resolve())
    found: dict[str, None] = {}
    for raw in inputs:
        text = str(raw)
        path = Path(text).expanduser()
        if path.exists():
            matches = [path]
        elif glob.has_magic(text):
            matches = [Path(m) for m in sorted(glob.glob(os.path.expanduser(text),
                                                         recursive=True))]
            if not matches:
                raise ImitateEvalError(f"{text}: the pattern matches no file or folder")
        else:
            raise ImitateEvalError(f"{text}: no such file or folder")
        files: list[str] = []
        for match in matches:
            match = match.resolve()
            if match.is_dir():
                files += sorted(_walk_sessions(str(match), exclude_dir))
            elif not _inside(str(match), exclude_dir) and (match == path.resolve()
                                                           or _is_session_name(match.name)):
                files.append(str(match))
        if not files:
            raise ImitateEvalError(f"{text}: no session file (suffixes "
                                   f"{', '.join(SESSION_SUFFIXES)}) found there")
        found.update(dict.fromkeys(files))
    return [Path(f) for f in found]


def _walk_sessions(folder: str, exclude_dir: str | None) -> Iterable[str]:
    for root, dirs, names in os.walk(folder):
        dirs[:] = [d for d in dirs if not d.startswith(".")
                   and not _inside(os.path.join(root, d), exclude_dir)]
        for name in names:
            path = os.path.join(root, name)
            if _is_session_name(name) and os.path.isfile(path):
                yield path


def content_hash(path: str | Path) -> str:
    """SHA-256 of the file's bytes, hex (what ``sha256sum`` prints)."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def name_fields(path: str | Path) -> dict[str, Any]:
    """Demonstrator and action (and NTU's setup, camera, replication) from a file name.

    NTU RGB+D names ``SsssCcccPpppRrrrAaaa``: performer ``Pppp`` is the demonstrator, ``Aaaa``
    the action. This project's synthetic sessions ``<program>_<shape>``: the body shape is the
    demonstrator, the program the action. Other names: nothing (the row's cells stay empty).
    """
    from .session import session_stem
    from .synth import BODY_SHAPES, PROGRAMS

    stem = session_stem(path)
    match = _NTU_NAME.search(stem)
    if match:
        setup, camera, performer, replication, action = match.groups()
        return {"demonstrator": f"P{performer}", "action": f"A{action}", "setup": int(setup),
                "camera": int(camera), "replication": int(replication)}
    program, _, shape = stem.partition("_")
    if program in PROGRAMS and shape in BODY_SHAPES:
        return {"demonstrator": shape, "action": program}
    return {}


# --------------------------------------------------------------------------------------------
# Settings and tasks


@dataclass(frozen=True)
class BatchSettings:
    """What every session of a batch is evaluated with (picklable: it travels to the workers).

    Attributes:
        robot: preset name or URDF path, as ``--robot`` gave it.
        config: the configuration.
        variants: mapping variants, in the order of the rows.
        frames: write a run folder per session and variant (frames.parquet, summary.json,
            joint_errors.csv).
        plots: write the run folders' plots and report.md too (implies ``frames``).
        animate: write each run folder's animation.gif too (implies ``plots``; off by default:
            the GIF is the slowest file of a run folder, and a batch rarely wants one each).
    """

    robot: str = "nao"
    config: Config = field(default_factory=Config)
    variants: tuple[str, ...] = ("galvvj",)
    frames: bool = False
    plots: bool = False
    animate: bool = False

    @property
    def writes_runs(self) -> bool:
        return self.frames or self.plots or self.animate

    @property
    def writes_plots(self) -> bool:
        return self.plots or self.animate


def settings_hash(settings: BatchSettings) -> str:
    """SHA-256 (first 16 hex digits) of what decides a row's figures: robot and configuration.

    A preset robot counts by name, a URDF by its content; the variant is a key column of its
    own, and ``--frames`` / ``--plots`` change which files are written, not the figures.
    """
    from .robot import PRESETS

    robot = settings.robot.strip().lower()
    if robot not in PRESETS:
        robot = f"urdf:{content_hash(settings.robot)}"
    text = json.dumps({"robot": robot, "config": settings.config.to_dict()}, sort_keys=True)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:16]


@dataclass(frozen=True)
class SessionTask:
    """One session for a worker: where it is, its label, where its run folders go, and its
    content hash where the batch knows it already (else the worker computes it)."""

    index: int
    path: Path
    label: str
    run_dir: Path | None = None
    content_hash: str | None = None


_WORKER_ROBOTS: dict[str, Any] = {}


def _worker_robot(name: str):
    """The robot of this process, loaded on first use (a worker keeps it for every session)."""
    from .robot import load_robot

    if name not in _WORKER_ROBOTS:
        _WORKER_ROBOTS[name] = load_robot(name)
    return _WORKER_ROBOTS[name]


def warm_worker(settings: BatchSettings) -> None:
    """Load the robot, the compiled kernels and every stage's imports in this process once.

    Runs as the process pool's initializer: a tiny noise-free synthetic session goes through the
    whole pipeline, so the first real session pays nothing extra.
    """
    from .simulate import _single_threaded_blas
    from .synth import synthesize

    robot = _worker_robot(settings.robot)
    session = synthesize("wave", "average", noise=False, duration_scale=0.1).session
    with _single_threaded_blas():
        for variant in settings.variants:
            try:
                result_row(pipeline.run_pipeline(session, robot, settings.config,
                                                 variant=variant))
            except ImitateEvalError:  # pragma: no cover - the real sessions will report it
                pass


def _blank_row(task: SessionTask, variant: str, status: str) -> dict[str, Any]:
    return {"session": task.label, "variant": variant, "status": status,
            "path": str(task.path)}


def _as_number(value: Any) -> Any:
    return math.nan if value is None else value


def _flat(key: str, value: Any) -> dict[str, Any]:
    """A summary figure as flat row columns: nested figures (``frames_by_mode``, ``floor``,
    ``fallbacks``...) as ``<key>_<name>``, a list of numbers as ``<key>_<i>``, an empty figure
    as nothing."""
    if isinstance(value, dict):
        out: dict[str, Any] = {}
        for name, item in value.items():
            out.update(_flat(f"{key}_{name}", item))
        return out
    if isinstance(value, (list, tuple)):
        return {f"{key}_{i}": _as_number(item) for i, item in enumerate(value)}
    return {key: _as_number(value)}


def _evaluated_frames(frames) -> int:
    """Frames the figures are taken over: those flagged ``evaluated`` (False while the robot
    settles from its initial posture); every frame where the table has no such column."""
    return int(np.count_nonzero(pipeline.evaluated_mask(frames)))


def result_row(result) -> dict[str, Any]:
    """The figures of one pipeline run as one flat row (no session identity, no timings).

    Args:
        result: a :class:`imitate_eval.pipeline.RunResult` (``summary`` and ``frames``).

    Returns:
        Every scalar of ``summary.json`` under its own name (a nested figure such as
        ``frames_by_mode`` as ``frames_by_mode_<key>``, see :func:`_flat`; settings and versions
        left out: the
        settings hash stands for them); ``evaluated_frames``; compare's ``mean_joint_error_rad``
        and ``max_joint_error_rad``; and for each joint J of Table 1 (``joint_error_table``) and
        of the ground-truth table (``truth_error_table``) its figures as ``joint_<J>_<column>``
        and ``truth_<J>_<column>``.
    """
    from .report import (
        JOINT_ERROR_COLUMNS,
        TRUTH_ERROR_COLUMNS,
        joint_error_rows,
        truth_error_rows,
    )

    row: dict[str, Any] = {}
    for key, value in result.summary.items():
        if key in _SUMMARY_SKIPPED:
            continue
        row.update(_flat(key, value))
    # The frames' columns as arrays where the run has them (pandas costs ~50 us a column).
    frames = result.frames if result.columns is None else result.columns
    row.setdefault("evaluated_frames", _evaluated_frames(frames))
    row["mean_joint_error_rad"], row["max_joint_error_rad"] = compare.joint_errors(frames)
    for prefix, names, rows in (("joint", JOINT_ERROR_COLUMNS, joint_error_rows(frames)),
                                ("truth", TRUTH_ERROR_COLUMNS, truth_error_rows(frames))):
        # The tables' rows as tuples (a DataFrame of them costs ~5 ms), column by column.
        for k, column in enumerate(names):
            if column not in ("joint", "role"):
                row.update({f"{prefix}_{values[0]}_{column}": values[k] for values in rows})
    return row


def _write_run_folder(result, run_dir: Path, settings: BatchSettings) -> None:
    """A ``map`` run folder: with ``plots`` its plots and report.md (and with ``animate`` its
    animation.gif), else its tables only, to which ``imitate-eval report`` can add the rest."""
    pipeline.write_run(result, run_dir, figures=settings.writes_plots,
                       animation=settings.animate)


def evaluate_task(task: SessionTask, settings: BatchSettings) -> list[dict[str, Any]]:
    """The rows of one session, one per variant; never raises for a bad session.

    Runs in a worker: reads the session once, runs every variant through the pipeline with the
    worker's robot, and (on request) writes the run folders. Timings in milliseconds: wall
    time of each part, and the process's CPU time for the whole session (``session_cpu_ms``:
    unlike wall time, not lengthened by other work on a busy machine).
    """
    from .ingest import read_session
    from .simulate import _single_threaded_blas

    started, cpu_started = time.perf_counter(), time.process_time()
    worker = f"{socket.gethostname()}:{os.getpid()}"
    identity: dict[str, Any] = {}
    try:
        stat = task.path.stat()
        identity = {"content_hash": task.content_hash or content_hash(task.path),
                    "file_size": stat.st_size, "file_mtime_ns": stat.st_mtime_ns}
        session = read_session(task.path)
        robot = _worker_robot(settings.robot)
    except Exception as exc:  # noqa: BLE001 - reported in the rows, the batch goes on
        return [_blank_row(task, v, compare._error_text(exc)) | identity
                for v in settings.variants]
    read_ms = 1e3 * (time.perf_counter() - started)
    rows = []
    for variant in settings.variants:
        row = _blank_row(task, variant, "ok") | identity
        clock = time.perf_counter()
        try:
            with _single_threaded_blas():
                result = pipeline.run_pipeline(session, robot, settings.config, variant=variant)
            ran = time.perf_counter()
            row.update(result_row(result))
            done = time.perf_counter()
            if task.run_dir is not None:
                _write_run_folder(result, task.run_dir / variant, settings)
        except Exception as exc:  # noqa: BLE001 - one variant failing leaves the others
            rows.append(_blank_row(task, variant, compare._error_text(exc)) | identity)
            continue
        finished = time.perf_counter()
        row.update(read_ms=read_ms, pipeline_ms=1e3 * (ran - clock),
                   row_ms=1e3 * (done - ran), write_ms=1e3 * (finished - done), worker=worker)
        rows.append(row)
    total_ms = 1e3 * (time.perf_counter() - started)
    cpu_ms = 1e3 * (time.process_time() - cpu_started)
    for row in rows:
        row.update(session_ms=total_ms, session_cpu_ms=cpu_ms)
    return rows


# --------------------------------------------------------------------------------------------
# Executors: the same three calls over an inline loop, a local process pool or Dask


class _InlineExecutor:
    """Runs each task in this process at submission (``--jobs 1``, and tests)."""

    def __init__(self, settings: BatchSettings) -> None:
        self.settings = settings

    def in_flight(self) -> int:
        return 1

    def submit(self, task: SessionTask) -> Future:
        future: Future = Future()
        try:
            future.set_result(evaluate_task(task, self.settings))
        except Exception as exc:  # noqa: BLE001 - delivered like a worker's failure
            future.set_exception(exc)
        return future

    def wait(self, futures: set) -> tuple[set, set]:
        return set(futures), set()

    def close(self, cancel: bool = False) -> None:
        pass


class _ProcessExecutor:
    """A local pool of warm worker processes, rebuilt if a worker dies."""

    def __init__(self, settings: BatchSettings, jobs: int) -> None:
        import multiprocessing

        self.settings = settings
        self.jobs = jobs
        # Workers start from a fresh interpreter (forkserver, else spawn): the parent may hold
        # threads (pyarrow's) that a plain fork would copy in an undefined state.
        methods = multiprocessing.get_all_start_methods()
        self.context = multiprocessing.get_context(
            "forkserver" if "forkserver" in methods else "spawn")
        self.pool = self._start()

    def in_flight(self) -> int:
        """Two sessions per worker: one running, one queued behind it."""
        return 2 * self.jobs

    def _start(self) -> ProcessPoolExecutor:
        return ProcessPoolExecutor(max_workers=self.jobs, mp_context=self.context,
                                   initializer=warm_worker, initargs=(self.settings,))

    def submit(self, task: SessionTask) -> Future:
        try:
            return self.pool.submit(evaluate_task, task, self.settings)
        except BrokenProcessPool:
            self.pool.shutdown(wait=False, cancel_futures=True)
            self.pool = self._start()
            return self.pool.submit(evaluate_task, task, self.settings)

    def wait(self, futures: set) -> tuple[set, set]:
        done, pending = wait_futures(futures, return_when=FIRST_COMPLETED)
        return set(done), set(pending)

    def close(self, cancel: bool = False) -> None:
        self.pool.shutdown(wait=not cancel, cancel_futures=cancel)


class _DaskExecutor:
    """Tasks on an existing Dask distributed cluster; its workers keep the robot between tasks."""

    def __init__(self, settings: BatchSettings, address: str, timeout_s: float) -> None:
        try:
            import distributed
        except ImportError:
            raise ImitateEvalError("--scheduler needs Dask distributed: pip install "
                                   "'imitate-eval[dask]'") from None
        self.distributed = distributed
        self.settings = settings
        try:
            self.client = distributed.Client(address, timeout=timeout_s, set_as_default=False)
        except (OSError, TimeoutError) as exc:
            raise ImitateEvalError(f"--scheduler {address}: cannot reach the Dask scheduler "
                                   f"({exc})") from None
        self.scattered = self.client.scatter(settings, broadcast=True)
        self.completed = distributed.as_completed(loop=self.client.loop)
        self._threads, self._asked = 1, -math.inf

    def in_flight(self) -> int:
        """Two sessions per worker thread of the cluster (asked again every 10 s: workers
        come and go)."""
        if time.monotonic() - self._asked > 10.0:
            self._asked = time.monotonic()
            self._threads = max(1, sum(self.client.nthreads().values()))
        return 2 * self._threads

    def submit(self, task: SessionTask):
        future = self.client.submit(evaluate_task, task, self.scattered, pure=False)
        self.completed.add(future)
        return future

    def wait(self, futures: set) -> tuple[set, set]:
        done = set(self.completed.next_batch(block=True))
        return done, set(futures) - done

    def close(self, cancel: bool = False) -> None:
        self.client.close()


# --------------------------------------------------------------------------------------------
# The batch


@dataclass(frozen=True)
class BatchProgress:
    """Where a batch stands; handed to the progress callback after each finished session."""

    total: int
    done: int
    failed: int
    skipped: int
    elapsed_s: float

    @property
    def remaining_s(self) -> float:
        """Time left at the rate of the sessions evaluated so far (NaN before the first)."""
        worked = self.done - self.skipped
        if self.done >= self.total:
            return 0.0
        if worked <= 0:
            return math.nan
        return self.elapsed_s / worked * (self.total - self.done)


ProgressCallback = Callable[[BatchProgress], None]


@dataclass(frozen=True)
class BatchResult(compare.ComparisonResult):
    """What :func:`run_batch` did: compare's result (``table``: sessions.parquet as written,
    input order then variant order; ``out_dir``; ``files`` written at the end; ``failures``,
    ``n_sessions``, ``n_failed_sessions``) and the run's counts.

    Attributes:
        evaluated: sessions evaluated in this run; ``skipped``: kept from an earlier run.
        elapsed_s: wall time of the whole run.
    """

    evaluated: int = 0
    skipped: int = 0
    elapsed_s: float = 0.0

    def describe(self) -> str:
        per = (f", {1e3 * self.elapsed_s / self.evaluated:.1f} ms per evaluated session"
               if self.evaluated else "")
        return (f"wrote {self.out_dir / SESSIONS_FILE}: {self.n_sessions} session(s) x "
                f"{self.table['variant'].nunique()} variant(s); {self.evaluated} evaluated, "
                f"{self.skipped} already done, {self.n_failed_sessions} failed; "
                f"{self.elapsed_s:.1f} s{per}")


class BatchInterrupted(ImitateEvalError):
    """The batch was stopped (Ctrl-C); what was finished is in sessions.parquet."""

    exit_code = 130


#: Integer identity columns that some rows lack: nullable integers, whatever rows came first.
_NULLABLE_INTEGERS = ("file_size", "file_mtime_ns", "setup", "camera", "replication")


def rows_frame(rows: Sequence[dict[str, Any]]) -> pd.DataFrame:
    """Rows as a table; the integer identity columns as nullable integers built from the
    Python values (through float64, nanosecond times would lose their last digits)."""
    table = pd.DataFrame(list(rows))
    for column in _NULLABLE_INTEGERS:
        if column in table.columns:
            table[column] = pd.array([row.get(column) for row in rows], dtype="Int64")
    return table


def _order_columns(table: pd.DataFrame) -> pd.DataFrame:
    lead = [c for c in LEADING_COLUMNS if c in table.columns]
    tail = [c for c in TIMING_COLUMNS if c in table.columns]
    middle = [c for c in table.columns if c not in lead and c not in tail]
    return table[lead + middle + tail]


def assemble_table(parts: Sequence[pd.DataFrame], labels: Sequence[str],
                   variants: Sequence[str]) -> pd.DataFrame:
    """One table from row chunks, ordered by input (label order) and then variant order."""
    parts = [p for p in parts if len(p)]
    if not parts:  # e.g. interrupted before the first session finished: still a batch table
        return pd.DataFrame(columns=list(LEADING_COLUMNS))
    table = pd.concat(parts, ignore_index=True, sort=False)
    position = {label: i for i, label in enumerate(labels)}
    rank = {variant: i for i, variant in enumerate(variants)}
    order = np.lexsort((table["variant"].map(rank).to_numpy(dtype=float),
                        table["session"].map(position).to_numpy(dtype=float)))
    table = table.iloc[order].reset_index(drop=True)
    # Column by column: astype with a mapping walks (and copies) every one of the ~300 columns.
    for c in _NULLABLE_INTEGERS:
        if c in table.columns and table[c].dtype != "Int64":
            table[c] = table[c].astype("Int64")
    return _order_columns(table)


def write_sessions_table(table: pd.DataFrame, path: Path) -> Path:
    """``sessions.parquet``, atomically (a reader never sees half of it)."""
    return write_atomic(path, lambda tmp: table.to_parquet(tmp, index=False))


def read_previous(path: Path) -> pd.DataFrame | None:
    """The rows of an earlier run in the same folder, or None where there is none."""
    if not path.is_file():
        return None
    try:
        table = pd.read_parquet(path)
    except Exception as exc:  # noqa: BLE001 - pyarrow raises many types for a bad file
        raise ImitateEvalError(f"cannot be read as Parquet ({exc}); move it away to start the "
                               f"batch afresh", path=path) from None
    missing = [c for c in ("session", "path", "status", "file_size", "file_mtime_ns",
                           *KEY_COLUMNS) if c not in table.columns]
    if missing:
        raise ImitateEvalError(f"is not a batch table (no column {missing[0]}); move it away "
                               f"or choose another --out", path=path)
    return table


def _reusable(previous: pd.DataFrame | None, settings: BatchSettings,
              key: str) -> dict[str, np.ndarray]:
    """Rows of an earlier run that can stand, by content hash: positions in ``previous`` of its
    ``ok`` rows under the same settings and version, one per variant asked now, in variant
    order (hashes lacking a variant are left out)."""
    if previous is None or not len(previous):
        return {}
    ok = previous[(previous["status"] == "ok") & (previous["settings_hash"] == key)
                  & (previous["tool_version"] == __version__)
                  & previous["variant"].isin(settings.variants)]
    ok = ok.drop_duplicates(["content_hash", "variant"])
    rank = {variant: i for i, variant in enumerate(settings.variants)}
    ok = ok.iloc[np.argsort(ok["variant"].map(rank).to_numpy(), kind="stable")]
    positions = previous.index.get_indexer(ok.index)
    groups = pd.Series(positions).groupby(ok["content_hash"].to_numpy(), sort=False).indices
    return {digest: positions[rows] for digest, rows in groups.items()
            if len(rows) == len(settings.variants)}


def _known_hash(previous: pd.DataFrame | None) -> dict[str, tuple[int, int, str]]:
    """Path -> (size, mtime_ns, content hash) of the earlier run's files."""
    if previous is None or not len(previous):
        return {}
    rows = previous.dropna(subset=["content_hash"]).drop_duplicates("path", keep="last")
    return {p: (int(s), int(m), h) for p, s, m, h in
            zip(rows["path"], rows["file_size"], rows["file_mtime_ns"], rows["content_hash"],
                strict=True)}


def _hash_if_unchanged(path: Path, known: dict[str, tuple[int, int, str]],
                       moved_candidates: bool) -> str | None:
    """The file's content hash without reading it when size and mtime are those of the earlier
    run (as make and git do); hashed now where it changed or might be a moved file; None where
    the worker may as well hash it."""
    entry = known.get(str(path))
    try:
        stat = path.stat()
    except OSError:
        return None  # the worker reports it
    if entry is not None and entry[:2] == (stat.st_size, stat.st_mtime_ns):
        return entry[2]
    if entry is not None or moved_candidates:
        try:
            return content_hash(path)
        except OSError:
            return None
    return None


def _kept_rows(previous: pd.DataFrame, kept: Sequence[tuple[np.ndarray, SessionTask]]
               ) -> pd.DataFrame:
    """An earlier run's rows of the sessions kept, under their current labels, paths and file
    stats (one vectorised selection: a resumed NTU run keeps some 100,000 sessions)."""
    if not kept:
        return previous.iloc[:0]
    positions = np.concatenate([rows for rows, _ in kept])
    repeats = [len(rows) for rows, _ in kept]
    table = previous.iloc[positions].reset_index(drop=True)
    stats = [task.path.stat() for _, task in kept]
    for column, values in (("session", [task.label for _, task in kept]),
                           ("path", [str(task.path) for _, task in kept]),
                           ("file_size", [st.st_size for st in stats]),
                           ("file_mtime_ns", [st.st_mtime_ns for st in stats])):
        table[column] = np.repeat(np.asarray(values, dtype=object), repeats)
    return table


def run_batch(
    inputs: Sequence[str | Path],
    out_dir: str | Path,
    *,
    variants: str | Sequence[str] = ("galvvj",),
    robot: str = "nao",
    config: Config | str | Path | None = None,
    jobs: int | None = None,
    scheduler: str | None = None,
    frames: bool = False,
    plots: bool = False,
    animate: bool = False,
    progress: ProgressCallback | None = None,
    dask_timeout_s: float = 30.0,
) -> BatchResult:
    """Evaluate every session of ``inputs`` with every variant; write the batch's files.

    Args:
        inputs: files, folders or glob patterns (:func:`discover_sessions`).
        out_dir: folder for ``sessions.parquet``, ``batch.md``, its plots and (on request)
            ``runs/<session>/<variant>/``; an earlier run's table there is resumed.
        variants: names from :data:`imitate_eval.pipeline.VARIANTS`, or a comma-separated string.
        robot: robot preset or URDF, loaded once per worker.
        config: a :class:`Config`, a TOML path, or None for the defaults.
        jobs: local worker processes (default ``os.cpu_count()``); 1 runs in this process.
        scheduler: a Dask scheduler address (``tcp://HOST:PORT``): the sessions go to that
            cluster instead of local processes (``jobs`` is then ignored).
        frames: write each session's run folder (frames.parquet, summary.json,
            joint_errors.csv, skeleton.parquet); ``plots``: with its plots and report.md too;
            ``animate``: with animation.gif too.
        progress: called after each finished session with a :class:`BatchProgress`.
        dask_timeout_s: how long to try to reach the Dask scheduler.

    Returns:
        The table and what was written. Failed sessions are rows with a non-``ok`` status.

    Raises:
        ImitateEvalError: bad inputs, variants, robot, configuration or ``jobs``, an unreadable
            earlier table, an unreachable scheduler (all before any session is evaluated).
        BatchInterrupted: on Ctrl-C, after saving the finished rows.
    """
    from .robot import load_robot

    started = time.perf_counter()
    given_out = Path(out_dir)
    # a file, a folder under a file, read-only, full: one error now, not after the sessions
    out_dir = check_output_dir(given_out)
    paths = discover_sessions(inputs, exclude=out_dir)
    settings = BatchSettings(robot=str(robot),
                             config=config if isinstance(config, Config) else load_config(config),
                             variants=compare.parse_variants(variants), frames=frames,
                             plots=plots, animate=animate)
    jobs = (os.cpu_count() or 1) if jobs is None else int(jobs)
    if jobs < 1:
        raise ImitateEvalError(f"--jobs must be at least 1, got {jobs}")
    load_robot(settings.robot)  # a bad --robot is one error now, not one per session
    key = settings_hash(settings)
    labels = compare.session_labels(paths)
    table_path = out_dir / SESSIONS_FILE
    previous = read_previous(table_path)
    run_root = out_dir / RUNS_DIR if settings.writes_runs else None

    reusable = _reusable(previous, settings, key)
    known = _known_hash(previous)
    current = {str(p) for p in paths}
    # A row of a file no longer among the inputs may be a moved one: hash new paths to find it.
    moved_candidates = previous is not None and bool(set(known) - current) and bool(reusable)

    needed = ("animation.gif" if settings.animate else
              "report.md" if settings.writes_plots else "frames.parquet")
    kept: list[tuple[np.ndarray, SessionTask]] = []
    todo: list[SessionTask] = []
    for i, (path, label) in enumerate(zip(paths, labels, strict=True)):
        digest = _hash_if_unchanged(path, known, moved_candidates)
        task = SessionTask(i, path, label, None if run_root is None else run_root / label,
                           digest)
        if digest in reusable and (task.run_dir is None or all(
                (task.run_dir / v / needed).is_file() for v in settings.variants)):
            kept.append((reusable[digest], task))
        else:
            todo.append(task)

    # Connecting to a scheduler may fail: before anything is written.
    executor = _executor(settings, jobs, scheduler, len(todo), dask_timeout_s) if todo else None
    out_dir.mkdir(parents=True, exist_ok=True)
    new_rows: list[dict[str, Any]] = []
    chunks: list[pd.DataFrame] = []
    skipped = len(kept)
    kept_table = [_kept_rows(previous, kept)] if kept else []
    state = {"done": skipped, "failed": 0, "last_write": time.perf_counter(), "write_s": 0.0}

    def checkpoint(force: bool = False) -> None:
        now = time.perf_counter()
        interval = max(CHECKPOINT_MIN_S, _CHECKPOINT_SHARE * state["write_s"])
        if not force and now - state["last_write"] < interval:
            return
        if new_rows:
            chunks.append(rows_frame(new_rows))
            new_rows.clear()
        write_sessions_table(assemble_table(kept_table + chunks, labels, settings.variants),
                             table_path)
        state["last_write"] = time.perf_counter()
        state["write_s"] = state["last_write"] - now

    def report() -> None:
        if progress is not None:
            progress(BatchProgress(total=len(paths), done=state["done"], failed=state["failed"],
                                   skipped=skipped, elapsed_s=time.perf_counter() - started))

    def finished(task: SessionTask, rows: list[dict[str, Any]]) -> None:
        identity = {"settings_hash": key, "tool_version": __version__, "robot": settings.robot,
                    **name_fields(task.path)}
        new_rows.extend(row | identity for row in rows)
        state["done"] += 1
        state["failed"] += any(r["status"] != "ok" for r in rows)
        report()
        checkpoint()

    report()
    if executor is not None:
        try:
            with _terminate_as_interrupt():
                _drain(executor, todo, settings, finished)
        except ImitateEvalError:
            executor.close(cancel=True)
            checkpoint(force=True)
            raise
        except KeyboardInterrupt:
            executor.close(cancel=True)
            checkpoint(force=True)
            raise BatchInterrupted(f"interrupted: {state['done']} of {len(paths)} session(s) "
                                   f"saved in {table_path}; run the same command again to "
                                   f"resume") from None
        executor.close()
    if new_rows:
        chunks.append(rows_frame(new_rows))
    table = assemble_table(kept_table + chunks, labels, settings.variants)
    files = (write_sessions_table(table, table_path),
             *write_batch_report(table, out_dir, settings=settings, key=key))
    return BatchResult(table=table, out_dir=given_out, files=files, evaluated=len(todo),
                       skipped=skipped, elapsed_s=time.perf_counter() - started)


@contextlib.contextmanager
def _terminate_as_interrupt():
    """SIGTERM (a cluster's job manager, ``kill``) stops the batch as Ctrl-C does: the finished
    rows are saved first."""
    def interrupt(signum, frame):
        raise KeyboardInterrupt

    try:
        previous = signal.signal(signal.SIGTERM, interrupt)
    except ValueError:  # not the main thread: leave the handler alone
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _executor(settings: BatchSettings, jobs: int, scheduler: str | None, n_tasks: int,
              dask_timeout_s: float):
    if scheduler:
        return _DaskExecutor(settings, scheduler, dask_timeout_s)
    if min(jobs, n_tasks) <= 1:
        return _InlineExecutor(settings)
    return _ProcessExecutor(settings, min(jobs, n_tasks))


def _drain(executor, todo: Sequence[SessionTask], settings: BatchSettings,
           finished: Callable[[SessionTask, list[dict[str, Any]]], None]) -> None:
    """Submit the tasks, at most ``executor.in_flight()`` at a time, handing each result to
    ``finished``.

    A task whose worker died (a crash, the system's out-of-memory killer) is tried once more in
    a fresh pool; twice is a failed row. Workers that die again and again with nothing finished
    in between (they cannot even start) end the batch with an error instead of a pool restart
    per session.
    """
    queue = list(reversed(todo))
    attempts: dict[int, int] = {}
    running: dict[Any, SessionTask] = {}
    lost_in_a_row = 0
    while queue or running:
        in_flight = executor.in_flight()
        while queue and len(running) < in_flight:
            task = queue.pop()
            running[executor.submit(task)] = task
        done, _ = executor.wait(set(running))
        for future in done:
            task = running.pop(future)
            try:
                rows = future.result()
                lost_in_a_row = 0
            except Exception as exc:  # noqa: BLE001 - a worker lost, not a bad session
                lost_in_a_row += 1
                if lost_in_a_row > 2 * in_flight + 2:
                    raise ImitateEvalError(f"the workers keep failing with nothing finished in "
                                           f"between ({compare._error_text(exc)}); stopped") \
                        from None
                attempts[task.index] = attempts.get(task.index, 0) + 1
                if attempts[task.index] < 2:
                    queue.append(task)
                    continue
                rows = [_blank_row(task, v, compare._error_text(exc)) for v in settings.variants]
            finished(task, rows)


# --------------------------------------------------------------------------------------------
# batch.md and its plots


def _ok(table: pd.DataFrame) -> pd.DataFrame:
    return table[table["status"] == "ok"] if len(table) else table


def _values(rows: pd.DataFrame, column: str) -> np.ndarray:
    if column not in rows.columns:
        return np.array([])
    values = rows[column].to_numpy(dtype=float)
    return values[np.isfinite(values)]


#: Per-session figures summarised across the collection in batch.md: (column, label, kind).
DISTRIBUTION_COLUMNS: tuple[tuple[str, str, str], ...] = (
    ("mean_wbf", "mean WBF", "sim"),
    ("mean_llf", "mean LLF", "sim"),
    ("min_wbf", "min WBF", "sim"),
    ("min_llf", "min LLF", "sim"),
    ("mean_joint_error_rad", "mean joint error (rad)", "err"),
    ("max_joint_error_rad", "max joint error (rad)", "err"),
    ("truth_mean_abs_error_rad", "error against truth (rad)", "err"),
    ("min_com_margin_m", "min COM margin (m)", "err"),
)


def distribution_table(table: pd.DataFrame) -> pd.DataFrame:
    """Per variant and figure, over the successful sessions: count, mean, sample std (ddof 1),
    minimum, median, 95th percentile (linear interpolation) and maximum."""
    records = []
    ok = _ok(table)
    for variant in dict.fromkeys(table["variant"]):
        rows = ok[ok["variant"] == variant]
        for column, label, _ in DISTRIBUTION_COLUMNS:
            values = _values(rows, column)
            record = {"variant": variant, "figure": column, "label": label,
                      "sessions": int(values.size)}
            if values.size:
                record.update(mean=float(values.mean()),
                              std=float(values.std(ddof=1)) if values.size > 1 else math.nan,
                              min=float(values.min()), median=float(np.median(values)),
                              p95=float(np.percentile(values, 95)), max=float(values.max()))
            records.append(record)
    return pd.DataFrame(records)


def group_table(table: pd.DataFrame, by: str) -> pd.DataFrame:
    """Per variant and value of ``by`` (``demonstrator`` or ``action``): successful sessions
    and the mean over them of mean WBF, mean LLF and mean joint error; empty where no file
    name carries ``by``."""
    ok = _ok(table)
    if by not in ok.columns or not ok[by].notna().any():
        return pd.DataFrame()
    ok = ok[ok[by].notna()]
    figures = [c for c in ("mean_wbf", "mean_llf", "mean_joint_error_rad") if c in ok.columns]
    grouped = ok.groupby(["variant", by], sort=False)[figures]
    summary = grouped.mean().join(grouped.size().rename("sessions")).reset_index()
    rank = {v: i for i, v in enumerate(dict.fromkeys(table["variant"]))}
    summary["_rank"] = summary["variant"].map(rank)
    return summary.sort_values(["_rank", by]).drop(columns="_rank").reset_index(drop=True)


def key_joint_errors(table: pd.DataFrame) -> pd.DataFrame:
    """Table 1 across the collection, per variant and key joint, over successful sessions: the
    mean of the per-session mean errors, the median and the largest of the per-session maxima,
    and the session holding that largest one."""
    from .report import KEY_JOINTS

    ok = _ok(table)
    records = []
    for variant in dict.fromkeys(table["variant"]):
        rows = ok[ok["variant"] == variant]
        for joint in KEY_JOINTS:
            mean_col = f"joint_{joint}_mean_abs_error_rad"
            max_col = f"joint_{joint}_max_abs_error_rad"
            if mean_col not in rows.columns:
                continue
            means, maxima = _values(rows, mean_col), rows[max_col].to_numpy(dtype=float)
            if not means.size:
                continue
            finite = np.isfinite(maxima)
            worst = int(np.argmax(np.where(finite, maxima, -np.inf)))
            records.append({"variant": variant, "joint": joint, "sessions": int(means.size),
                            "mean_of_means_rad": float(means.mean()),
                            "median_of_maxima_rad": float(np.median(maxima[finite])),
                            "largest_max_rad": float(maxima[worst]),
                            "largest_max_session": str(rows["session"].iloc[worst])})
    return pd.DataFrame(records)


#: Failures listed one by one in batch.md (the rest are counted; all are in sessions.parquet).
MAX_LISTED_FAILURES = 50


def batch_markdown(table: pd.DataFrame, *, settings: BatchSettings, key: str,
                   figures: Sequence[str] = tuple(FIGURES)) -> str:
    """The deterministic ``batch.md``: settings, overview, distributions, Table 1 across the
    collection, groups, failures, figures (no timings: they stay in sessions.parquet)."""
    n_sessions = int(table["session"].nunique()) if len(table) else 0
    variants = list(dict.fromkeys(table["variant"])) if len(table) else list(settings.variants)
    lines = [
        "# Batch evaluation",
        "",
        f"Robot `{settings.robot}`; variants {', '.join(f'`{v}`' for v in variants)}; "
        f"{n_sessions} session(s); settings hash `{key}`. {_versions_sentence()}",
        "",
        "Similarities are the paper's WBF and LLF indices (1 = identical); errors are in "
        "radians: `joint` is |robot - human| over the mapped joints (Table 1), `truth` the "
        "mean |target - true| where a session has ground truth. Every figure is per session "
        "first, then summarised over the successful sessions. Timings are in "
        f"`{SESSIONS_FILE}` only.",
        "",
        "## Overview",
        "",
    ]
    header = ["variant", "sessions", "ok", "failed", "frames", "evaluated frames",
              "duration (s)", "walks", "COM outside (steps)"]
    body = []
    for variant in variants:
        rows = table[table["variant"] == variant]
        ok = _ok(rows)
        body.append([variant, str(len(rows)), str(len(ok)), str(len(rows) - len(ok)),
                     _fmt(_values(ok, "frames").sum(), "int"),
                     _fmt(_values(ok, "evaluated_frames").sum(), "int"),
                     f"{_values(ok, 'duration_s').sum():.1f}",
                     _fmt(_values(ok, "walks").sum(), "int"),
                     _fmt(_values(ok, "com_outside_support_steps").sum(), "int")])
    lines += _markdown_table(header, body)

    distribution = distribution_table(table)
    if len(distribution) and distribution["sessions"].gt(0).any():
        lines += ["", "## Distributions over the sessions", "",
                  "Mean, sample standard deviation, minimum, median, 95th percentile and "
                  "maximum of each per-session figure.", ""]
        header = ["variant", "figure", "sessions", "mean", "std", "min", "median", "p95", "max"]
        kinds = {column: kind for column, _, kind in DISTRIBUTION_COLUMNS}
        body = [[r["variant"], r["label"], str(r["sessions"]),
                 *(_fmt(r.get(s, math.nan), kinds[r["figure"]])
                   for s in ("mean", "std", "min", "median", "p95", "max"))]
                for r in distribution.to_dict("records") if r["sessions"]]
        lines += _markdown_table(header, body)

    joints = key_joint_errors(table)
    if len(joints):
        lines += ["", "## Table 1 across the collection (key joints, rad)", "",
                  "Per joint: the mean of the sessions' mean |robot - human|, the median of "
                  "their maxima, and the largest maximum with its session.", ""]
        header = ["variant", "joint", "sessions", "mean of means", "median of maxima",
                  "largest max", "in session"]
        body = [[r["variant"], r["joint"], str(r["sessions"]),
                 _fmt(r["mean_of_means_rad"], "err"), _fmt(r["median_of_maxima_rad"], "err"),
                 _fmt(r["largest_max_rad"], "err"), f"`{r['largest_max_session']}`"]
                for r in joints.to_dict("records")]
        lines += _markdown_table(header, body)

    for by, title in (("demonstrator", "Per demonstrator"), ("action", "Per action")):
        groups = group_table(table, by)
        if not len(groups):
            continue
        lines += ["", f"## {title}", "",
                  "Means over the successful sessions of each group.", ""]
        header = ["variant", by, "sessions", "mean WBF", "mean LLF", "mean joint error"]
        body = [[r["variant"], str(r[by]), str(int(r["sessions"])),
                 _fmt(r.get("mean_wbf"), "sim"), _fmt(r.get("mean_llf"), "sim"),
                 _fmt(r.get("mean_joint_error_rad"), "err")]
                for r in groups.to_dict("records")]
        lines += _markdown_table(header, body)

    failed = table[table["status"] != "ok"] if len(table) else table
    if len(failed):
        lines += ["", "## Failures", "",
                  f"{failed['session'].nunique()} session(s), {len(failed)} row(s):", ""]
        lines += [f"- `{r['session']}` / `{r['variant']}`: {r['status']}"
                  for r in failed.head(MAX_LISTED_FAILURES).to_dict("records")]
        if len(failed) > MAX_LISTED_FAILURES:
            lines.append(f"- ... and {len(failed) - MAX_LISTED_FAILURES} more row(s) in "
                         f"`{SESSIONS_FILE}`")
    if figures:
        lines += ["", "## Figures", ""]
        for name in figures:
            lines += [f"### {FIGURES[name]}", "", f"![{FIGURES[name]}]({name})", ""]
    return "\n".join(lines).rstrip("\n") + "\n"


def _pyplot():
    from .report import _pyplot as pyplot

    return pyplot()


def _save(fig, path: Path) -> Path:
    from .report import _save_figure

    return _save_figure(fig, path)


def plot_similarity_distribution(table: pd.DataFrame, path: Path) -> Path:
    """Histograms of the sessions' mean WBF and mean LLF, one colour per variant."""
    plt = _pyplot()
    ok = _ok(table)
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), gridspec_kw=dict(
        left=0.07, right=0.98, top=0.88, bottom=0.13, wspace=0.25))
    for ax, column, label in ((axes[0], "mean_wbf", "mean WBF"),
                              (axes[1], "mean_llf", "mean LLF")):
        every = _values(ok, column)
        bins = np.linspace(every.min(), every.max(), 31) if every.size and np.ptp(every) > 0 \
            else 30
        for variant in dict.fromkeys(table["variant"]):
            values = _values(ok[ok["variant"] == variant], column)
            if values.size:
                ax.hist(values, bins=bins, alpha=0.6, label=f"{variant} ({values.size})")
        ax.set_xlabel(f"{label} of a session")
        ax.set_ylabel("sessions")
        ax.grid(alpha=0.3)
    if axes[0].get_legend_handles_labels()[0]:
        axes[0].legend(fontsize="small")
    fig.suptitle("Similarity across the collection")
    return _save(fig, path)


def plot_joint_errors(table: pd.DataFrame, path: Path) -> Path:
    """Box plots of the per-session mean |robot - human| of each key joint (first variant)."""
    from .report import KEY_JOINTS

    plt = _pyplot()
    ok = _ok(table)
    variant = next(iter(dict.fromkeys(table["variant"])), None)
    rows = ok[ok["variant"] == variant]
    joints = [j for j in KEY_JOINTS if _values(rows, f"joint_{j}_mean_abs_error_rad").size]
    fig, ax = plt.subplots(figsize=(11, 4.5), gridspec_kw=dict(
        left=0.08, right=0.98, top=0.92, bottom=0.22))
    if joints:
        ax.boxplot([_values(rows, f"joint_{j}_mean_abs_error_rad") for j in joints],
                   tick_labels=joints, showfliers=True)
        ax.tick_params(axis="x", rotation=35)
    else:
        ax.text(0.5, 0.5, "no successful session", ha="center", va="center",
                transform=ax.transAxes)
    ax.set_ylabel("mean |robot - human| of a session (rad)")
    ax.set_title(f"Table 1 across the collection ({variant}, {len(rows)} sessions)")
    ax.grid(axis="y", alpha=0.3)
    return _save(fig, path)


def _groups(table: pd.DataFrame) -> dict[str, pd.DataFrame]:
    groups = {by: group_table(table, by) for by in ("demonstrator", "action")}
    return {by: g for by, g in groups.items() if len(g)}


def plot_groups(table: pd.DataFrame, path: Path) -> Path:
    """Mean WBF and LLF per demonstrator and per action (first variant)."""
    groups = _groups(table)
    plt = _pyplot()
    variant = next(iter(dict.fromkeys(table["variant"])))
    fig, axes = plt.subplots(len(groups), 1, figsize=(11, 3.5 * len(groups)), squeeze=False,
                             gridspec_kw=dict(left=0.08, right=0.98, top=0.95, bottom=0.12,
                                              hspace=0.6))
    for ax, (by, g) in zip(axes[:, 0], groups.items(), strict=True):
        g = g[g["variant"] == variant]
        x = np.arange(len(g))
        for column, label, marker in (("mean_wbf", "WBF", "o"), ("mean_llf", "LLF", "s")):
            ax.plot(x, g[column].to_numpy(dtype=float), marker, label=label)
        step = max(1, len(g) // 40)  # at most ~40 tick labels
        ax.set_xticks(x[::step], [str(v) for v in g[by]][::step],
                      rotation=60 if len(g) > 12 else 0, fontsize="small")
        ax.set_ylabel(f"mean over sessions ({variant})")
        ax.set_title(f"per {by}")
        ax.grid(alpha=0.3)
        ax.legend(fontsize="small")
    return _save(fig, path)


def _plotted_columns(table: pd.DataFrame) -> list[str]:
    """The columns the plots draw (with the Markdown, what decides that a report is unchanged)."""
    from .report import KEY_JOINTS

    wanted = ["session", "variant", "status", "demonstrator", "action", "mean_wbf", "mean_llf",
              *(f"joint_{j}_mean_abs_error_rad" for j in KEY_JOINTS)]
    return [c for c in wanted if c in table.columns]


def _report_digest(table: pd.DataFrame, markdown: str) -> str:
    digest = hashlib.sha256(markdown.encode("utf-8"))
    for column in _plotted_columns(table):
        values = table[column]
        digest.update(column.encode("utf-8") + b"\x00")
        if pd.api.types.is_numeric_dtype(values):
            digest.update(values.to_numpy(dtype=np.float64, na_value=np.nan).tobytes())
        else:
            digest.update("\x1f".join(map(str, values.tolist())).encode("utf-8"))
    return digest.hexdigest()[:16]


def write_batch_report(table: pd.DataFrame, out_dir: Path, *, settings: BatchSettings,
                       key: str) -> tuple[Path, ...]:
    """``batch.md`` and its plots in ``out_dir``, each written atomically; their paths.

    Left as they are when an earlier run wrote them from the same figures (the last line of
    batch.md holds a digest of what they show): a resumed run with nothing new draws nothing.
    """
    plots = {"batch_similarity.png": plot_similarity_distribution,
             "batch_joint_errors.png": plot_joint_errors}
    if _groups(table):
        plots["batch_groups.png"] = plot_groups
    else:
        (out_dir / "batch_groups.png").unlink(missing_ok=True)  # an earlier run's, now stale
    markdown = batch_markdown(table, settings=settings, key=key, figures=list(plots))
    digest = _report_digest(table, markdown)
    markdown += f"\n<!-- figures and tables from data digest {digest} -->\n"
    md_path = out_dir / MARKDOWN_FILE
    paths = [out_dir / name for name in plots]
    unchanged = (md_path.is_file() and md_path.read_text(encoding="utf-8") == markdown
                 and all(p.is_file() for p in paths))
    if not unchanged:
        for path, plot in zip(paths, plots.values(), strict=True):
            plot(table, path)
        write_text_atomic(md_path, markdown)
    return (md_path, *paths)
