"""Whole collections: ``imitate-eval batch`` against one ``imitate-eval map`` per session.

``run()`` returns JSON-able figures (``nox -s bench`` runs it through ``benchmarks/run.py``;
``python benchmarks/run.py batch`` runs it alone). All in one run, on the same sessions:

* Sessions: ``N_SESSIONS`` synthetic NTU-length takes: 90-frame (3 s at 30 fps) slices, every
  45 frames, of the synthetic programs (experiment1, walk, wave) of every body shape, seeds 0,
  1, ... with Kinect-like noise. Each is written as an NTU RGB+D ``.skeleton`` file named
  ``SsssCcccPpppRrrrAaaa`` (performer = body shape, action = program), what a user of NTU
  feeds the command, and as a Parquet session file.
* ``batch_skeleton`` / ``batch_parquet``: ``imitate-eval batch FOLDER --out DIR --jobs 2``
  (no plots, no run folders) as a subprocess, wall time from launch to exit: interpreter start,
  imports, the two workers' start and warm-up, every session, ``sessions.parquet`` and
  ``batch.md`` with its plots. ``per_session_wall_ms`` is that wall time over the sessions.
  The worker-side means per session (reading, pipeline, row) come from ``sessions.parquet``.
* ``fixed_s`` and ``marginal_ms``: the same command on the first ``N_SMALL`` sessions too;
  the marginal cost of a session is the difference of the two wall times over the difference
  of the session counts, the fixed cost what is left. The NTU estimates are fixed + takes x
  marginal, for NTU RGB+D 60 (56,880 takes) and 120 (114,480), and per hour of this machine.
* ``resume_wall_s``: the same command again over the skeleton sessions (everything done).
* ``map``: ``imitate-eval map SESSION --out DIR`` per session on the first ``N_MAP`` skeleton
  sessions, two at a time (both cores, as the batch's two workers), wall time over the
  sessions: what the same work cost before ``batch``, extrapolated per session.
* ``stage_cpu_ms_per_session``: CPU time of each stage of a session (hash, read, mapping,
  modes, simulation, similarity, frames table, summary, row) in one warm process, on the first
  ``N_STAGES`` skeleton sessions.
* ``plain_loop``: the library's pipeline (read, ``pipeline.run_pipeline``) in a loop in two
  warm processes over the skeleton sessions, from a barrier after their warm-up to the last
  one done: the work itself, without the batch's rows, files and bookkeeping.

Timings depend on what else runs on the machine (the 1-minute load average is recorded): the
ratios come from one run, and each row's CPU time (``session_cpu_ms``) gives the cost of a
session on idle cores, ``idle_estimate_per_session_wall_ms`` = mean CPU time / 2 workers.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

N_SESSIONS = 540
N_SMALL = 60
N_MAP = 16
N_STAGES = 30
FRAMES = 90
STRIDE = 45
NTU_60_TAKES = 56_880
NTU_120_TAKES = 114_480
JOBS = 2


def _command() -> list[str]:
    script = Path(sys.executable).with_name("imitate-eval")
    if script.is_file():
        return [str(script)]
    return [sys.executable, "-c", "import sys; from imitate_eval.cli import main; "
            "sys.argv[0] = 'imitate-eval'; main()"]


def write_ntu_skeleton(session, path: Path, body_id: int = 72057594037931101) -> Path:
    """An NTU RGB+D ``.skeleton`` file of one body (format: the NTU RGB+D README): frame count;
    per frame the body count, the body line (bodyID, clipped edges, hand confidences and
    states, restricted, lean, tracking state), the joint count and 25 joint lines (x y z,
    depth and colour pixels, orientation, tracking state). Pixels and orientations are
    placeholders (the tool reads neither); a joint that is not tracked is written at 0 0 0."""
    lines = [str(session.n_frames)]
    points = np.where(np.isfinite(session.points_m), session.points_m, 0.0)
    for f in range(session.n_frames):
        left, right = (int(v) for v in session.hand_state[f])
        lines += ["1", f"{body_id} 0 1 {left} 1 {right} 0 0.0 0.0 2", "25"]
        lines += [f"{x:.7g} {y:.7g} {z:.7g} 256.0 212.0 960.0 540.0 1 0 0 0 {int(state)}"
                  for (x, y, z), state in zip(points[f], session.joint_state[f], strict=True)]
    path.write_text("\n".join(lines) + "\n", encoding="ascii")
    return path


def make_sessions(folder: Path, n: int = N_SESSIONS) -> tuple[Path, Path]:
    """Write ``n`` NTU-length sessions as .skeleton files and as Parquet; their two folders."""
    from imitate_eval.ingest import write_session
    from imitate_eval.session import make_session
    from imitate_eval.synth import BODY_SHAPES, PROGRAMS, synthesize

    skeleton_dir, parquet_dir = folder / "skeleton", folder / "parquet"
    skeleton_dir.mkdir(parents=True)
    parquet_dir.mkdir(parents=True)
    count, seed = 0, 0
    while count < n:
        for p, program in enumerate(PROGRAMS):
            for s, shape in enumerate(BODY_SHAPES):
                full = synthesize(program, shape, seed=seed, noise=True).session
                for k, start in enumerate(range(0, full.n_frames - FRAMES + 1, STRIDE)):
                    if count == n:
                        break
                    cut = slice(start, start + FRAMES)
                    piece = make_session(
                        full.points_m[cut], joint_state=full.joint_state[cut],
                        hand_state=full.hand_state[cut], face_angles_rad=None,
                        truth_rad={j: v[cut] for j, v in full.truth_rad.items()})
                    name = f"S{seed + 1:03d}C001P{s + 1:03d}R{k + 1:03d}A{p + 1:03d}"
                    write_ntu_skeleton(piece, skeleton_dir / f"{name}.skeleton")
                    write_session(piece, parquet_dir / f"{name}.parquet")
                    count += 1
        seed += 1
    return skeleton_dir, parquet_dir


def _run(arguments: list[str]) -> float:
    started = time.perf_counter()
    subprocess.run(_command() + arguments, check=True, stdout=subprocess.DEVNULL,
                   stderr=subprocess.DEVNULL)
    return time.perf_counter() - started


def _batch(inputs: list[str], out: Path) -> dict:
    wall = _run(["batch", *inputs, "--out", str(out), "--jobs", str(JOBS)])
    table = pd.read_parquet(out / "sessions.parquet")
    n = int(table["session"].nunique())
    ok = table[table["status"] == "ok"]
    figures = {"sessions": n, "failed": int((table["status"] != "ok").sum()),
               "wall_s": round(wall, 2), "per_session_wall_ms": round(1e3 * wall / n, 2)}
    for column in ("read_ms", "pipeline_ms", "row_ms", "session_ms", "session_cpu_ms"):
        figures[f"worker_mean_{column}"] = round(float(ok[column].mean()), 2)
    # CPU time is what a session costs whatever else runs; with JOBS workers on JOBS idle cores
    # the wall time per session is about CPU time / JOBS.
    figures["idle_estimate_per_session_wall_ms"] = round(
        float(ok["session_cpu_ms"].mean()) / JOBS, 2)
    figures["load_average_1min_after"] = round(os.getloadavg()[0], 2)
    return figures


def _maps(paths: list[Path], out: Path) -> dict:
    """``imitate-eval map`` per session, ``JOBS`` subprocesses at a time."""
    started = time.perf_counter()
    running: list[subprocess.Popen] = []
    for k, path in enumerate(paths):
        while len(running) >= JOBS:
            running.pop(0).wait()
        running.append(subprocess.Popen(_command() + ["map", str(path), "--out",
                                                      str(out / f"run{k}")],
                                        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
    codes = [process.wait() for process in running]
    wall = time.perf_counter() - started
    written = sum((out / f"run{k}" / "report.md").is_file() for k in range(len(paths)))
    return {"sessions": len(paths), "runs_written": written, "nonzero_exits": sum(
        1 for c in codes if c), "wall_s": round(wall, 2),
        "per_session_wall_ms": round(1e3 * wall / len(paths), 1)}


def _loop_worker(paths: list[str], barrier, results) -> None:
    from imitate_eval import pipeline
    from imitate_eval.batch import BatchSettings, warm_worker
    from imitate_eval.ingest import read_session
    from imitate_eval.robot import load_robot

    warm_worker(BatchSettings())
    robot = load_robot("nao")
    barrier.wait()
    for path in paths:
        pipeline.run_pipeline(read_session(path), robot)
    results.put(time.perf_counter())


def _plain_loop(paths: list[Path]) -> dict:
    context = multiprocessing.get_context("spawn")
    barrier = context.Barrier(JOBS + 1)
    results = context.Queue()
    workers = [context.Process(target=_loop_worker, args=([str(p) for p in paths[k::JOBS]],
                                                          barrier, results))
               for k in range(JOBS)]
    for worker in workers:
        worker.start()
    barrier.wait()
    started = time.perf_counter()
    finished = max(results.get() for _ in workers)
    for worker in workers:
        worker.join()
    wall = finished - started
    return {"sessions": len(paths), "wall_s": round(wall, 2),
            "per_session_wall_ms": round(1e3 * wall / len(paths), 2)}


def stage_cpu_ms(paths: list[Path], repeats: int = 2) -> dict:
    """CPU time (``time.process_time``) of each stage of a batch session, in one warm process,
    per session: the content hash, reading, the floor (find and level), mapping, modes,
    simulation, similarity, the frames table (with the evaluated flags and the robot's
    dynamics), the summary and the row; the stages are those of
    :func:`imitate_eval.pipeline.run_pipeline`, called one by one. The first pass over the
    sessions warms up and is not counted."""
    from imitate_eval import pipeline
    from imitate_eval.batch import content_hash, result_row
    from imitate_eval.config import Config
    from imitate_eval.floor import find_floor, level_session
    from imitate_eval.ingest import read_session
    from imitate_eval.mapping import AngleRules
    from imitate_eval.modes import plan_modes
    from imitate_eval.robot import load_robot
    from imitate_eval.similarity import evaluate_similarity
    from imitate_eval.simulate import simulate

    robot, config = load_robot("nao"), Config()
    rules = AngleRules.from_config(config.mapping)
    names = ("hash", "read", "floor", "mapping", "modes", "simulation", "similarity",
             "frames_table", "summary", "row")
    totals = dict.fromkeys(names, 0.0)
    for rep in range(repeats + 1):
        for path in paths:
            stamps = [time.process_time()]
            content_hash(path)
            stamps.append(time.process_time())
            session = read_session(path)
            stamps.append(time.process_time())
            floor = find_floor(session, config.floor)
            levelled = level_session(session, floor)
            stamps.append(time.process_time())
            mapping = pipeline.map_targets(levelled, robot, config)
            stamps.append(time.process_time())
            plan = plan_modes(levelled, config)
            stamps.append(time.process_time())
            sim = simulate(robot, mapping, plan, config.balance, frame_times=session.time_s,
                           frame_numbers=session.frame)
            stamps.append(time.process_time())
            similarity = evaluate_similarity(robot, sim.q, levelled.points_m, rules)
            stamps.append(time.process_time())
            columns = pipeline.frame_columns(session, mapping, plan, sim, similarity)
            columns["evaluated"] = pipeline.evaluated_frames(columns, config.evaluation)
            columns.update(pipeline.robot_dynamics_columns(columns, robot, config, sim.q))
            frames = pd.DataFrame(columns)
            stamps.append(time.process_time())
            summary = pipeline.summarize(session, robot, config, "galvvj", mapping, sim, columns)
            summary["floor"] = floor.describe()
            stamps.append(time.process_time())
            result_row(pipeline.RunResult(session, robot, config, "galvvj", mapping, plan, sim,
                                          similarity, frames, summary, floor, levelled,
                                          columns))
            stamps.append(time.process_time())
            if rep:  # the first pass warms up
                for name, before, after in zip(names, stamps[:-1], stamps[1:], strict=True):
                    totals[name] += after - before
    figures = {name: round(1e3 * total / (repeats * len(paths)), 2)
               for name, total in totals.items()}
    figures["total"] = round(sum(figures.values()), 2)
    return figures


def _say(what: str, figures):
    print(f"  {what}: {figures}", file=sys.stderr, flush=True)
    return figures


def run() -> dict:
    load_at_start = round(os.getloadavg()[0], 2)
    with tempfile.TemporaryDirectory(prefix="bench-batch-") as tmp:
        tmp_path = Path(tmp)
        started = time.perf_counter()
        skeleton_dir, parquet_dir = make_sessions(tmp_path / "sessions")
        made_s = time.perf_counter() - started
        skeletons = sorted(skeleton_dir.iterdir())
        small_dir = tmp_path / "small"
        small_dir.mkdir()
        for path in skeletons[:N_SMALL]:
            os.symlink(path, small_dir / path.name)

        loop = _say("plain pipeline loop", _plain_loop(skeletons))
        batch_skeleton = _say("batch, .skeleton",
                              _batch([str(skeleton_dir)], tmp_path / "out-skeleton"))
        small = _say("batch, first sessions", _batch([str(small_dir)], tmp_path / "out-small"))
        resume_s = _say("batch again (resumed)", _run([
            "batch", str(skeleton_dir), "--out", str(tmp_path / "out-skeleton"),
            "--jobs", str(JOBS)]))
        batch_parquet = _say("batch, .parquet",
                             _batch([str(parquet_dir)], tmp_path / "out-parquet"))
        maps = _say("map per session", _maps(skeletons[:N_MAP], tmp_path / "maps"))
        stages = _say("CPU per stage", stage_cpu_ms(skeletons[:N_STAGES]))

    n, n_small = batch_skeleton["sessions"], small["sessions"]
    marginal_s = (batch_skeleton["wall_s"] - small["wall_s"]) / (n - n_small)
    fixed_s = small["wall_s"] - n_small * marginal_s

    def hours(takes: int) -> float:
        return round((fixed_s + takes * marginal_s) / 3600, 2)

    return {
        "sessions": f"{n} synthetic NTU-length takes ({FRAMES} frames at 30 fps), noise on",
        "jobs": JOBS,
        "cpu_count": os.cpu_count(),
        "load_average_1min_at_start": load_at_start,
        "sessions_made_s": round(made_s, 1),
        "batch_skeleton": batch_skeleton,
        "batch_parquet": batch_parquet,
        "batch_skeleton_first_sessions": small,
        "fixed_s": round(fixed_s, 2),
        "marginal_ms": round(1e3 * marginal_s, 2),
        "resume_wall_s": round(resume_s, 2),
        "map_one_subprocess_per_session": maps,
        "plain_pipeline_loop": loop,
        "stage_cpu_ms_per_session": stages,
        "map_over_batch_per_session": round(maps["per_session_wall_ms"]
                                            / batch_skeleton["per_session_wall_ms"], 1),
        "ntu60_takes": NTU_60_TAKES,
        "ntu60_hours_batch": hours(NTU_60_TAKES),
        "ntu60_hours_map": round(NTU_60_TAKES * maps["per_session_wall_ms"] / 3.6e6, 1),
        "ntu120_takes": NTU_120_TAKES,
        "ntu120_hours_batch": hours(NTU_120_TAKES),
        "ntu120_hours_map": round(NTU_120_TAKES * maps["per_session_wall_ms"] / 3.6e6, 1),
        "sessions_per_hour_batch": round(3600 / marginal_s),
        # From CPU time (what a session costs on idle cores, whatever else ran meanwhile).
        "ntu60_hours_idle_estimate": round(
            NTU_60_TAKES * batch_skeleton["idle_estimate_per_session_wall_ms"] / 3.6e6, 2),
        "ntu120_hours_idle_estimate": round(
            NTU_120_TAKES * batch_skeleton["idle_estimate_per_session_wall_ms"] / 3.6e6, 2),
    }


if __name__ == "__main__":
    print(json.dumps(run(), indent=2))
