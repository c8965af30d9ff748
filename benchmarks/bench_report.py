"""What one ``map`` run costs end to end, and what its parts cost, on two shipped sessions.

For each session, in one warm process: reading the session file; the pipeline (mapping, modes,
simulation, similarity) and, within it, the ZMP and base-pose columns (one forward-kinematics
pass and a support polygon per frame); then the report's parts: the four paper figures, the
support-polygon figure, and the animation (scene and GIF). Then writing the run directory as
``map`` does (``pipeline.write_run``): the tables only (``figures=False``: frames.parquet,
skeleton.parquet, summary.json, joint_errors.csv), everything but the animation, and all of it;
``end_to_end_in_process_s`` is reading + pipeline + the whole ``write_run``. Last, the command
itself: ``imitate-eval map SESSION --out DIR`` as a subprocess, wall time from launch to exit
(interpreter start, imports, loading the compiled kernels from numba's cache, the run, writing
it); ``map_command_startup_s`` is what that costs beyond the in-process end to end. Each part is
timed ``repeats`` times and the fastest kept; shares are of times measured in the same run, so
they hold on any machine. ``cpu`` and ``cpu_end_to_end`` give the same parts' CPU seconds (this
process's and the finished subprocess's), which a busy machine disturbs less than wall time.
"""

from __future__ import annotations

import itertools
import resource
import subprocess
import tempfile
import time
from pathlib import Path

# the same command line as the batch benchmark's (benchmarks/ is on the path: run.py is there)
from bench_batch import _command

#: CPU seconds (this process and its finished children) of the fastest run of each part timed
#: by :func:`_best`, by the part's name: less disturbed than wall time by a busy machine.
_CPU_S: dict[str, float] = {}


def _cpu_s() -> float:
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    return time.process_time() + children.ru_utime + children.ru_stime


def _best(function, repeats: int, name: str | None = None) -> float:
    """The fastest of ``repeats`` runs, wall seconds (its CPU seconds in ``_CPU_S[name]``)."""
    times = []
    for _ in range(repeats):
        started, cpu_started = time.perf_counter(), _cpu_s()
        function()
        times.append((time.perf_counter() - started, _cpu_s() - cpu_started))
    wall, cpu = min(times)
    if name is not None:
        _CPU_S[name] = cpu
    return wall


def _write_figures(result, session_path: Path, repeats: int, out: Path) -> dict:
    """Writing the run as ``map`` does, in this process, and the command as a subprocess."""
    from imitate_eval.ingest import read_session
    from imitate_eval.pipeline import write_run

    runs = itertools.count()

    def write(**options):
        write_run(result, out / f"run{next(runs)}", **options)

    def command():
        subprocess.run([*_command(), "map", str(session_path), "--out",
                        str(out / f"run{next(runs)}")], check=True, capture_output=True)

    parts = {"read_s": lambda: read_session(session_path),
             "write_tables_s": lambda: write(figures=False),
             "write_run_without_animation_s": lambda: write(animation=False),
             "write_run_s": write,
             "map_command_s": command}
    return {name: _best(part, repeats, name) for name, part in parts.items()}


def _session_figures(session_path: Path, robot, repeats: int) -> dict:
    from imitate_eval import animation, report
    from imitate_eval.ingest import read_session
    from imitate_eval.pipeline import run_pipeline, with_robot_dynamics
    from imitate_eval.replay import replay

    session = read_session(session_path)
    _CPU_S.clear()
    result = run_pipeline(session, robot)         # warms every cache and compiled kernel
    frames, config, q = result.frames, result.config, result.simulation.q
    plain = frames.drop(columns=[c for c in frames.columns
                                 if c.startswith(("zmp_", "base_world", "base_quat"))])
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)

        def paper_figures():
            report.plot_trajectories(frames, "left", out / "l.png")
            report.plot_trajectories(frames, "right", out / "r.png")
            report.plot_similarity(frames, out / "s.png")
            report.plot_similarity_links(frames, out / "sl.png")

        def polygon_figure():
            report.plot_support_polygon(frames, out / "p.png", replay(frames, robot, "fsr"), 0.01)

        def gif():
            animation.write_result_animation(result, out / "a.gif")

        parts = {
            "pipeline_s": _best(lambda: run_pipeline(session, robot), repeats, "pipeline_s"),
            "zmp_and_base_columns_s": _best(
                lambda: with_robot_dynamics(plain, robot, config, q), repeats),
            "paper_figures_s": _best(paper_figures, repeats),
            "support_polygon_figure_s": _best(polygon_figure, repeats),
            "animation_s": _best(gif, repeats),
        }
        size = (out / "a.gif").stat().st_size
        parts.update(_write_figures(result, session_path, repeats, out))
    # The ZMP columns are part of the pipeline: not counted twice.
    total = (parts["pipeline_s"] + parts["paper_figures_s"] + parts["support_polygon_figure_s"]
             + parts["animation_s"])
    time_s = frames["time_s"].to_numpy()
    gif_frames = len(animation.sample_frames(
        time_s, keep=animation.lowest_wbf_frames(time_s, frames["wbf"].to_numpy()))[0])
    return {"frames": int(session.n_frames), **{k: round(v, 3) for k, v in parts.items()},
            "animation_share_of_map": round(parts["animation_s"] / total, 3),
            "zmp_share_of_pipeline": round(parts["zmp_and_base_columns_s"]
                                           / parts["pipeline_s"], 3),
            "animation_ms_per_gif_frame": round(1000 * parts["animation_s"] / gif_frames, 1),
            "animation_mb": round(size / 1e6, 3), **_end_to_end(parts),
            "cpu": {k: round(v, 3) for k, v in _CPU_S.items()},
            "cpu_end_to_end": _end_to_end(_CPU_S)}


def _end_to_end(parts: dict) -> dict:
    """The in-process end to end, the command's start-up, and what each share of it is."""
    in_process = parts["read_s"] + parts["pipeline_s"] + parts["write_run_s"]
    command = parts["map_command_s"]
    return {"end_to_end_in_process_s": round(in_process, 3),
            "map_command_startup_s": round(command - in_process, 3),
            "shares_of_map_command": {
                "read": round(parts["read_s"] / command, 3),
                "pipeline": round(parts["pipeline_s"] / command, 3),
                "write_tables": round(parts["write_tables_s"] / command, 3),
                "plots_and_report": round((parts["write_run_s"] - parts["write_tables_s"])
                                          / command, 3),
                "of_which_animation": round((parts["write_run_s"]
                                             - parts["write_run_without_animation_s"])
                                            / command, 3),
                "startup": round((command - in_process) / command, 3)}}


def run(repeats: int = 3) -> dict:
    from imitate_eval.robot import load_robot

    root = Path(__file__).resolve().parents[1] / "datasets" / "synthetic"
    robot = load_robot("nao")
    return {stem: _session_figures(root / f"{stem}.parquet", robot, repeats)
            for stem in ("experiment1_average", "walk_average")}
