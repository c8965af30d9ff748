"""The ``imitate-eval`` command line: parses arguments and calls the library, nothing more.

Library code raises :class:`~imitate_eval.errors.ImitateEvalError`; here, and only here, such an
error becomes a one-line message on stderr and a non-zero exit code (never a traceback). The same
wrapper (:func:`reports_errors`) turns the other ways a run can end into one line as well:
SIGINT and SIGTERM (exit 130 and 143, after the writers removed their temporaries), an
operating-system error, memory exhaustion, input nested too deeply to parse, and, as a last
resort, an unexpected exception ("internal error", exit 1; ``IMITATE_EVAL_DEBUG=1`` shows the
traceback instead).
"""

from __future__ import annotations

import contextlib
import functools
import math
import os
import signal
import sys
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import typer

from . import __version__
from .errors import ImitateEvalError, Interrupted


class _OneLineUsageErrors(typer.core.TyperGroup):
    """The command group, with the parser's own errors (a missing argument, an unknown option,
    a value of the wrong type) in one line too, exit 2, instead of a usage box."""

    def main(self, args=None, prog_name=None, complete_var=None, standalone_mode=True,
             **extra: Any) -> Any:
        if not standalone_mode:
            return super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        try:
            result = super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        except Exception as exc:
            # The parser's errors (click's ClickException, vendored by newer Typers) by their
            # interface: a message and an exit code.
            if not (hasattr(exc, "format_message") and isinstance(getattr(exc, "exit_code", None),
                                                                  int)):
                raise
            context = getattr(exc, "ctx", None)
            command = context.command_path if context is not None else "imitate-eval"
            typer.echo(f"imitate-eval: {_one_line(exc.format_message())} (see '{command} "
                       f"--help')", err=True)
            sys.exit(exc.exit_code)
        sys.exit(result if isinstance(result, int) else 0)



class _PlainFlags:
    """Help without a type after ``--help`` (Typer shows ``<bool>`` after every flag)."""

    def get_help_option(self, ctx):
        option = super().get_help_option(ctx)
        if option is not None:
            option.metavar = ""
        return option


class _Group(_PlainFlags, _OneLineUsageErrors):
    """The command group: plain flags in the help, parser errors in one line."""


class _Command(_PlainFlags, typer.core.TyperCommand):
    """A command whose arguments go by their metavars alone: ``SESSION`` or ``SESSIONS...`` in
    the usage line (Typer writes ``{session}``), and no Python type beside them in the help
    (Typer writes ``<list[Path]>``); the help text says what they are."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        for param in self.params:
            if isinstance(param, typer.core.TyperArgument):
                param.display_type_rich = lambda ctx: None

    def collect_usage_pieces(self, ctx) -> list[str]:
        pieces = [self.options_metavar] if self.options_metavar else []
        for param in self.get_params(ctx):
            if isinstance(param, typer.core.TyperArgument):
                name = (param.metavar or param.name.upper()) + ("..." if param.nargs != 1 else "")
                pieces.append(name if param.required else f"[{name}]")
        return pieces


app = typer.Typer(
    name="imitate-eval",
    help="Evaluate human-to-humanoid whole-body imitation (GA-LVVJ, Zhang et al. 2018) on "
         "recorded Kinect v2 sessions.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    cls=_Group,
)

#: What the help lists for ``synth`` (``synth.BODY_SHAPES``, ``synth.PROGRAMS``,
#: ``synth.SESSION_FORMATS``; a test keeps them equal), written out so that ``--help`` does not
#: import the synthesiser.
_SHAPES_HELP = "average, tall, short, broad, slim"
_PROGRAMS_HELP = "experiment1, walk, wave"
_FORMATS_HELP = "parquet, csv, csv.gz"


def _progress_bar(command: str) -> Callable[[int, int, str, bool], None]:
    """A progress line on stderr, ``command [###...] done/total name``: redrawn in place on a
    terminal, one line per step in a log file."""
    show = _progress_printer()

    def progress(done: int, total: int, name: str, ok: bool = True) -> None:
        show(f"{command} {_bar(done, total)} {done}/{total} {name}{'' if ok else ' FAILED'}",
             done == total)

    return progress

#: Signals that end a run cleanly: the writers' temporaries go, the exit code is 128 + number.
STOP_SIGNALS = tuple(getattr(signal, name) for name in ("SIGINT", "SIGTERM", "SIGHUP")
                     if hasattr(signal, name))


@dataclass(frozen=True)
class Failure:
    """How a command that raised ``exc`` ends: exit code, one-line message, and whether the
    exception is one the tool expects (False: an internal error, a bug to report)."""

    exit_code: int
    message: str
    expected: bool = True


def _one_line(text: str, limit: int = 400) -> str:
    text = " ".join(str(text).split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def describe_failure(exc: BaseException) -> Failure:
    """The exit code and the one-line message of a command that raised ``exc``."""
    if isinstance(exc, ImitateEvalError):
        return Failure(exc.exit_code, exc.one_line())
    if isinstance(exc, Interrupted):
        return Failure(exc.exit_code, f"interrupted by {exc.name}; no output was left "
                                      "half-written")
    if isinstance(exc, KeyboardInterrupt):
        return Failure(128 + signal.SIGINT, "interrupted by SIGINT; no output was left "
                                            "half-written")
    if isinstance(exc, MemoryError):
        return Failure(1, "out of memory: the input is too large for this machine")
    if isinstance(exc, RecursionError):
        return Failure(1, "the input is nested too deeply to be read")
    if isinstance(exc, OSError):
        where = f"{exc.filename}: " if getattr(exc, "filename", None) else ""
        return Failure(1, _one_line(f"{where}{exc.strerror or exc}"))
    return Failure(1, _one_line(f"internal error ({type(exc).__name__}: {exc}); please report "
                                f"it with the command that caused it"), expected=False)


@contextlib.contextmanager
def signals_as_exceptions() -> Iterator[None]:
    """While the block runs, SIGINT raises KeyboardInterrupt and SIGTERM/SIGHUP raise
    :class:`Interrupted`; once one arrived, further ones are ignored so that the clean-up on the
    way out is not cut short. Signals the caller ignores (``nohup``) stay ignored; outside the
    main thread nothing changes (Python delivers signals there only)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {}

    def stop(number: int, _frame: Any) -> None:
        for other in previous:
            signal.signal(other, signal.SIG_IGN)
        if number == signal.SIGINT:
            raise KeyboardInterrupt
        raise Interrupted(number, signal.Signals(number).name)

    for number in STOP_SIGNALS:
        current = signal.getsignal(number)
        if current is signal.SIG_IGN:
            continue
        previous[number] = current
        signal.signal(number, stop)
    try:
        yield
    finally:
        for number, handler in previous.items():
            signal.signal(number, handler)


def reports_errors(command: Callable[..., Any]) -> Callable[..., Any]:
    """Run a command so that every way it can fail ends in ``imitate-eval: <one line>`` on
    stderr and the exit code of :func:`describe_failure`."""

    @functools.wraps(command)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            with signals_as_exceptions():
                return command(*args, **kwargs)
        except (typer.Exit, typer.Abort, typer.exceptions.TyperException):
            raise
        except BaseException as exc:  # noqa: BLE001 - the one place where everything ends
            if isinstance(exc, SystemExit | GeneratorExit):
                raise
            failure = describe_failure(exc)
            if not failure.expected and os.environ.get("IMITATE_EVAL_DEBUG"):
                raise
            with contextlib.suppress(OSError, ValueError):  # stderr itself may be gone
                typer.echo(f"imitate-eval: {failure.message}", err=True)
            raise typer.Exit(failure.exit_code) from None

    return wrapper


def _bar(done: int, total: int, width: int = 30) -> str:
    filled = round(width * done / total) if total else width
    return f"[{'#' * filled}{'.' * (width - filled)}]"


def _progress_printer(every_s: float = 0.0) -> Callable[[str, bool], None]:
    """``show(line, last)``: on a terminal, one line redrawn in place; in a log file, one line
    per call (at most one per ``every_s`` seconds, and always the last)."""
    import time

    on_terminal = sys.stderr.isatty()
    shown = [-math.inf]

    def show(line: str, last: bool) -> None:
        if on_terminal:
            typer.echo(f"\r{line}\033[K", err=True, nl=last)
            return
        now = time.monotonic()
        if last or now - shown[0] >= every_s:
            shown[0] = now
            typer.echo(line, err=True)

    return show


def _duration(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    seconds = round(seconds)
    return f"{seconds // 3600}:{seconds // 60 % 60:02d}:{seconds % 60:02d}"


def _print_version(value: bool) -> None:
    if value:
        typer.echo(f"imitate-eval {__version__}")
        raise typer.Exit()


@app.callback()
def _top_level(
    version: Annotated[bool, typer.Option(
        "--version", callback=_print_version, is_eager=True, metavar="",
        help="Print the version and exit.")] = False,
) -> None:
    pass


RobotOption = Annotated[str, typer.Option(
    "--robot", metavar="NAME|TOML|URDF",
    help="Robot preset (nao, romeo, talos, icub, g1), a robot description file (.toml, "
         "docs/robots.md) or a URDF file with Aldebaran joint names.")]
RerunOption = Annotated[bool, typer.Option(
    "--rerun", metavar="",
    help="Also write recording.rrd, the run in 3D with its time series, for the Rerun viewer "
         "(needs the optional rerun-sdk package: the 'rerun' extra).")]
def _frame_rate(value: float | None) -> float | None:
    if value is not None and not (math.isfinite(value) and 1.0 <= value <= 1000.0):
        raise typer.BadParameter(f"{value} is not a frame rate from 1 to 1000 frames/s")
    return value


FpsOption = Annotated[float | None, typer.Option(
    "--fps", metavar="RATE", callback=_frame_rate,
    help="Frame rate of a recording that stores no timestamps (node-kinect2 body frames, "
         "ExerciseCheck, Azure Kinect files without times).")]
ConfigOption = Annotated[Path | None, typer.Option(
    "--config", metavar="TOML",
    help="TOML file overriding thresholds and gains (see docs/configuration.md).")]


@app.command("map", cls=_Command)
@reports_errors
def map_cli(
    session: Annotated[Path, typer.Argument(
        metavar="SESSION", help="Session file (.csv, .csv.gz, .parquet) or a recording in an "
                                "importable format.")],
    robot: RobotOption = "nao",
    out: Annotated[Path | None, typer.Option(
        "--out", metavar="DIR", help="Run directory (default reports/<session stem>/).")] = None,
    config: ConfigOption = None,
    body: Annotated[int | None, typer.Option(
        "--body", metavar="ID", help="Body id to use when the file holds several.")] = None,
    rerun: RerunOption = False,
    fps: FpsOption = None,
) -> None:
    """Map every frame through GA-LVVJ, switch modes, balance, evaluate and report."""
    from .pipeline import run_map

    result = run_map(session, robot=robot, out=out, config_path=config, body=body, rerun=rerun,
                     fps=fps)
    typer.echo(result.describe())


@app.command("report", cls=_Command)
@reports_errors
def report_cli(
    run_dir: Annotated[Path, typer.Argument(metavar="RUN_DIR",
                                            help="A finished run directory.")],
    robot: Annotated[str | None, typer.Option(
        "--robot", metavar="NAME|URDF",
        help="The run's robot, needed for the animation and the feet when it was a URDF file "
             "(a preset is read from summary.json).")] = None,
    rerun: RerunOption = False,
) -> None:
    """Rebuild the tables, plots, animation and report.md of a finished run."""
    from .atomic import check_output_dir
    from .report import rebuild_report

    if run_dir.is_dir():
        check_output_dir(run_dir, option="RUN_DIR")
    robot_model = None
    if robot is not None:
        from .robot import load_robot

        robot_model = load_robot(robot)
    path = rebuild_report(run_dir, robot_model, rerun=rerun)
    typer.echo(f"wrote {path}")


@app.command("compare", cls=_Command)
@reports_errors
def compare_cli(
    sessions: Annotated[list[Path], typer.Argument(
        metavar="SESSIONS", help="Session files, one per demonstrator.")],
    variants: Annotated[str, typer.Option(
        "--variants", metavar="LIST", help="Comma-separated: galvvj, single-torso, world-frame, "
                                           "ik, peer.")] = "galvvj,single-torso,world-frame,ik",
    out: Annotated[Path, typer.Option("--out", metavar="DIR", help="Output directory.")]
        = Path("reports/comparison"),
    robot: RobotOption = "nao",
    config: ConfigOption = None,
    jobs: Annotated[int | None, typer.Option(
        "--jobs", metavar="N", help="Parallel sessions (default: all cores).")] = None,
    animate: Annotated[bool, typer.Option(
        "--animate", metavar="",
        help="Also write an animation per session and variant (animations/<session>_<variant>"
             ".gif; about 2 s each per 10 s of session).")] = False,
) -> None:
    """Map each session with each mapping variant and compare them across demonstrators."""
    from .compare import compare_sessions

    result = compare_sessions(sessions, variants, out, robot=robot, config=config, jobs=jobs,
                              progress=_progress_bar("compare"), animate=animate)
    for row in result.failures.to_dict("records"):
        typer.echo(f"imitate-eval: {row['session']} ({row['variant']}): {row['status']}",
                   err=True)
    typer.echo(result.describe())
    if len(result.failures):
        raise typer.Exit(1)


@app.command("batch", cls=_Command)
@reports_errors
def batch_cli(
    inputs: Annotated[list[Path], typer.Argument(
        metavar="INPUTS",
        help="Session files, folders (searched recursively for every format map reads) or glob "
             "patterns (quote them to keep the shell from expanding them).")],
    out: Annotated[Path, typer.Option(
        "--out", metavar="DIR",
        help="Output folder (sessions.parquet, batch.md; resumed when run again).")],
    variants: Annotated[str, typer.Option(
        "--variants", metavar="LIST",
        help="Comma-separated: galvvj, single-torso, world-frame, ik.")] = "galvvj",
    robot: RobotOption = "nao",
    config: ConfigOption = None,
    jobs: Annotated[int | None, typer.Option(
        "--jobs", metavar="N", help="Local worker processes (default: all cores).")] = None,
    scheduler: Annotated[str | None, typer.Option(
        "--scheduler", metavar="ADDRESS",
        help="Dask scheduler address tcp://HOST:PORT: evaluate on that cluster (needs the dask "
             "extra of imitate-eval).")] = None,
    plots: Annotated[bool, typer.Option(
        "--plots/--no-plots", metavar="",
        help="Per-session run folders with plots and report.md too (plotting costs far more "
             "than evaluating).")] = False,
    frames: Annotated[bool, typer.Option(
        "--frames/--no-frames", metavar="",
        help="Per-session run folders with frames.parquet, summary.json and "
             "joint_errors.csv.")] = False,
    animate: Annotated[bool, typer.Option(
        "--animate/--no-animate", metavar="",
        help="Per-session run folders with plots, report.md and animation.gif (the slowest "
             "file of a run).")] = False,
) -> None:
    """Evaluate whole collections: one row per session and variant in sessions.parquet.

    A session that fails is a row with its error; the command exits 1 at the end when any did.
    Run it again with the same inputs and settings to resume: finished sessions are skipped.
    """
    from .batch import BatchProgress, run_batch

    show = _progress_printer(every_s=10.0)

    def progress(state: BatchProgress) -> None:
        skipped = f", {state.skipped} already done" if state.skipped else ""
        show(f"batch {_bar(state.done, state.total)} {state.done}/{state.total} sessions, "
             f"{state.failed} failed{skipped}, {_duration(state.remaining_s)} left",
             state.done == state.total)

    result = run_batch(inputs, out, variants=variants, robot=robot, config=config, jobs=jobs,
                       scheduler=scheduler, frames=frames, plots=plots, animate=animate,
                       progress=progress)
    typer.echo(result.describe())
    if result.n_failed_sessions:
        typer.echo(f"imitate-eval: {result.n_failed_sessions} of {result.n_sessions} "
                   f"session(s) failed (their errors are in the status column of "
                   f"{result.out_dir / 'sessions.parquet'} and listed in batch.md)", err=True)
        raise typer.Exit(1)


@app.command("check", cls=_Command)
@reports_errors
def check_cli(
    run_dir: Annotated[Path, typer.Argument(metavar="RUN_DIR",
                                            help="A finished run directory.")],
    golden: Annotated[Path, typer.Option("--golden", metavar="DIR",
                                         help="Golden output directory.")],
    tol: Annotated[list[str] | None, typer.Option(
        "--tol", metavar="PATTERN=VALUE",
        help="Tolerance override COLUMN=VALUE (glob patterns allowed), repeatable.")] = None,
) -> None:
    """Exit 1, naming what moved, when a run differs from golden outputs beyond tolerance.

    Exit 2 when the two folders cannot be compared (a file missing, different frames).
    """
    from .golden import check_run, parse_tolerances

    result = check_run(run_dir, golden, parse_tolerances(tol))
    typer.echo(f"{run_dir}: {result.describe()}")
    if not result.ok:
        raise typer.Exit(1)


@app.command("learn", cls=_Command)
@reports_errors
def learn_cli(
    sessions: Annotated[list[Path], typer.Argument(
        metavar="SESSIONS", help="Demonstrations of one motion.")],
    joints: Annotated[str, typer.Option("--joints", metavar="LIST",
                                        help="Comma-separated robot joints.")],
    components: Annotated[int, typer.Option(
        "--components", metavar="K",
        help="GMM components K (a wave needs about 4 per oscillation).")] = 20,
    out: Annotated[Path, typer.Option("--out", metavar="DIR", help="Output directory.")]
        = Path("reports/learn"),
    robot: RobotOption = "nao",
) -> None:
    """Learn one generalised trajectory from several demonstrations (DTW, GMM, GMR)."""
    from .atomic import check_output_dir
    from .learn import learn_motion, write_learned

    check_output_dir(out)
    motion = learn_motion(sessions, joints, components=components, robot=robot,
                          progress=_progress_bar("learn"))
    for path in write_learned(motion, out):
        typer.echo(f"wrote {path}")
    failure = motion.robot_check.failure if motion.robot_check is not None else None
    if failure is not None:
        raise ImitateEvalError(f"the learned motion fails its check on the robot: {failure} "
                               f"(see {Path(out) / 'learned.md'})")


@app.command("synth", cls=_Command)
@reports_errors
def synth_cli(
    program: Annotated[str, typer.Argument(
        metavar="PROGRAM", help=f"{_PROGRAMS_HELP}, or 'all'.")],
    out: Annotated[Path, typer.Option("--out", metavar="DIR",
                                      help="Output folder for the sessions.")]
        = Path("reports/synthetic"),
    demonstrators: Annotated[str, typer.Option(
        "--demonstrators", metavar="SHAPES",
        help=f"Comma-separated body shapes, of: {_SHAPES_HELP}.")] = "average",
    seed: Annotated[int, typer.Option("--seed", metavar="N", help="Random seed.")] = 0,
    noise: Annotated[bool, typer.Option("--noise/--no-noise", metavar="",
                                        help="Kinect-like noise on or off.")] = True,
    fmt: Annotated[str, typer.Option("--format", metavar="FORMAT",
                                     help=f"One of {_FORMATS_HELP}.")] = "parquet",
    robot: Annotated[str, typer.Option(
        "--robot", metavar="NAME|TOML|URDF",
        help="Pose the demonstrator by this robot's own joint angles (the truth names its "
             "joints; docs/robots.md).")] = "nao",
) -> None:
    """Write synthetic demonstrator sessions with their true joint angles (true_J columns)."""
    from .atomic import check_output_dir
    from .synth import BODY_SHAPES, PROGRAMS, SESSION_FORMATS, synthesize, write_synthetic

    programs = PROGRAMS if program == "all" else (program,)
    shapes = [name.strip() for name in demonstrators.split(",") if name.strip()]
    problems = [f"unknown program {p!r} (known: {', '.join(PROGRAMS)}, all)"
                for p in programs if p not in PROGRAMS]
    problems += [f"--demonstrators: unknown body shape {s!r} (known: {', '.join(BODY_SHAPES)})"
                 for s in shapes if s not in BODY_SHAPES]
    if not shapes:
        problems.append(f"--demonstrators is empty (known: {', '.join(BODY_SHAPES)})")
    if fmt not in SESSION_FORMATS:
        problems.append(f"--format: unknown format {fmt!r} (known: {', '.join(SESSION_FORMATS)})")
    if problems:  # checked before anything is written
        raise ImitateEvalError("; ".join(problems))
    robot_model = None
    if robot.strip().lower() != "nao":
        from .robot import load_robot

        robot_model = load_robot(robot)
    check_output_dir(out)
    for name in programs:
        for shape in shapes:
            result = synthesize(name, shape, seed=seed, noise=noise, robot=robot_model)
            path = write_synthetic(result, out, fmt)
            typer.echo(f"wrote {path} ({result.session.n_frames} frames, "
                       f"{'noisy' if noise else 'noise-free'}, seed {seed})")


@app.command("import", cls=_Command)
@reports_errors
def import_cli(
    source: Annotated[Path, typer.Argument(
        metavar="FILE", help="A recording: NTU .skeleton, KinectReader .csv, Kinectron, "
                             "node-kinect2 or ExerciseCheck .json, Azure Kinect .json or .csv "
                             "(recognised by its content).")],
    out: Annotated[Path, typer.Option(
        "--out", metavar="SESSION", help="Session file to write (.parquet, .csv, .csv.gz).")],
    body: Annotated[int | None, typer.Option(
        "--body", metavar="ID", help="Body to keep: its id or index.")] = None,
    fps: FpsOption = None,
) -> None:
    """Convert a recording in another real format into a session file."""
    from .atomic import check_output_file
    from .importers import import_recording
    from .ingest import session_file_kind, write_session

    check_output_file(out)
    session_file_kind(out)
    session = import_recording(source, body=body, fps=fps)
    path = write_session(session, out)
    typer.echo(f"wrote {path} ({session.n_frames} frames)")


def main() -> None:  # pragma: no cover - console entry point
    sys.exit(app())
