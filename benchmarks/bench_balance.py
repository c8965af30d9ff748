"""Balancer speed: time per 20-ms step (kinematics included) and a 10-minute session end to end.

``run()`` returns JSON-able figures (``nox -s bench`` runs it through ``benchmarks/run.py``):

* ``noisy_session``: a 10-minute noisy session at 30 fps (>= 18,000 frames): the shipped
  synthetic programs (``experiment1``, ``walk``, ``wave``, every body shape in turn, Kinect-like
  noise, seed k for the k-th part) concatenated and re-timed as one continuous recording, run
  through the real stages: ``mapping.map_session``, ``modes.plan_modes``, ``simulate.simulate``.
  Reported over ``REPEATS`` runs (best and median): the mean wall time of one balancer step as
  the simulation measures it (kinematics, QP build and solve, integration and contact
  projection; the project's target is <= 100 us); the whole ``simulate`` call's wall and CPU
  time over its steps (``simulate_*_per_step_us``: everything the loop does per step besides,
  the mode states, the walk, recording, and the set-up and frames table); the share of steps
  by solver path, the Schur solves per step, and the end-to-end seconds (mapping + modes +
  simulation; writing a run is in ``bench_report``).
* ``smooth_session``: the same for a hand-made 10-minute session (smooth arm and head motion, a
  stand on one foot and a ten-step walk every 30 s), one run.
* ``qp``: build + solve alone at fixed states, per path (closed form, clipped, active set, a
  cold start, Clarabel), and one kinematics snapshot.
* ``against_reference`` (only with ``--reference SRC`` of ``benchmarks/run.py``, or the
  environment variable ``IMITATE_EVAL_REFERENCE``): another version of the package (e.g. a
  ``git archive`` of an earlier commit's ``src/``), imported under another name, simulates the
  same sessions in the same process, alternating with this one run by run (REFERENCE_REPEATS
  pairs, the order swapped every pair); reported: each version's mean step per run (wall
  time, as the simulation measures it) and its CPU time per step (``process_time`` of the
  whole ``simulate`` call, set-up and frames included, over its steps: less disturbed by a
  busy machine), the medians, the median of the per-pair ratios (this / reference), and the
  largest difference between the two versions' outputs.
* ``reference_matvec_us``: a fixed 12 x 31 matrix-vector product (best of many), measured
  before each run: shared machines vary by a factor of two or more from minute to minute, so
  figures from different machines or moments compare through it.
"""

from __future__ import annotations

import importlib.util
import os
import statistics
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pandas as pd

from imitate_eval.balance import PATHS, build_qp, solve_qp, support_polygon
from imitate_eval.balance_tasks import JointLimits, imitation_tasks, support_constraints
from imitate_eval.config import Config
from imitate_eval.kinematics import KinematicsEvaluator
from imitate_eval.mapping import MappingResult, map_session
from imitate_eval.modes import STEP_COLUMNS, WALK_COMMAND_COLUMNS, ModePlan, plan_modes
from imitate_eval.robot import load_robot
from imitate_eval.session import make_session
from imitate_eval.simulate import _single_threaded_blas, simulate
from imitate_eval.synth import BODY_SHAPES, PROGRAMS, synthesize

FPS = 30.0
CYCLE_S = 30.0
#: Frames of the noisy session: 10 minutes at 30 fps.
NOISY_FRAMES = 18_000
#: Runs of the noisy session (best and median reported).
REPEATS = 3
#: Pairs of runs (this version, the reference) per session in ``against_reference``.
REFERENCE_REPEATS = 7


def noisy_session(min_frames: int = NOISY_FRAMES, fps: float = FPS):
    """One continuous noisy session of at least ``min_frames`` frames: synthetic programs in
    turn (every shape in turn, seed k for part k), concatenated and re-timed at ``fps``.

    Returns ``(session, parts)``: parts is the ``(program, shape, seed)`` of each piece.
    """
    pieces, parts, frames = [], [], 0
    shapes = list(BODY_SHAPES)
    k = 0
    while frames < min_frames:
        program, shape = PROGRAMS[k % len(PROGRAMS)], shapes[(k // len(PROGRAMS)) % len(shapes)]
        piece = synthesize(program, shape, seed=k, noise=True, fps=fps).session
        pieces.append(piece)
        parts.append((program, shape, k))
        frames += piece.n_frames
        k += 1
    points = np.concatenate([p.points_m for p in pieces])
    n = len(points)
    session = make_session(
        points, source="ten_minutes_noisy.synthetic", time_s=np.arange(n) / fps,
        frame=np.arange(n), joint_state=np.concatenate([p.joint_state for p in pieces]),
        hand_state=np.concatenate([p.hand_state for p in pieces]),
        face_angles_rad=np.concatenate([p.face_angles_rad for p in pieces]),
        truth_rad={name: np.concatenate([p.truth_rad[name] for p in pieces])
                   for name in pieces[0].truth_rad})
    return session, parts


def _smooth_window(t: np.ndarray, start: float, end: float, ramp: float) -> np.ndarray:
    """0 outside [start, end], 1 inside, with cosine ramps of ``ramp`` seconds."""
    up = np.clip((t - start) / ramp, 0, 1)
    down = np.clip((end - t) / ramp, 0, 1)
    return 0.5 - 0.5 * np.cos(np.pi * np.minimum(up, down))


def hand_made_session(robot, duration_s: float = 600.0, fps: float = FPS):
    """Targets and a mode plan built by hand: ``(MappingResult, ModePlan, frame_times)``."""
    n = int(round(duration_s * fps))
    t = np.arange(n) / fps
    angles = np.tile(robot.initial_joint_angles(), (n, 1))

    def set_joint(name: str, values: np.ndarray) -> None:
        angles[:, robot.joint_index[name]] = values

    tau = 2 * np.pi
    set_joint("LShoulderPitch", 1.2 + 0.6 * np.sin(tau * 0.30 * t))
    set_joint("RShoulderPitch", 1.2 + 0.6 * np.sin(tau * 0.37 * t + 1.0))
    set_joint("LShoulderRoll", 0.35 + 0.25 * np.sin(tau * 0.50 * t))
    set_joint("RShoulderRoll", -0.35 - 0.25 * np.sin(tau * 0.45 * t + 0.5))
    set_joint("LElbowRoll", -0.8 + 0.4 * np.sin(tau * 0.60 * t))
    set_joint("RElbowRoll", 0.8 - 0.4 * np.sin(tau * 0.55 * t + 2.0))
    set_joint("LElbowYaw", -1.0 + 0.5 * np.sin(tau * 0.20 * t))
    set_joint("RElbowYaw", 1.0 - 0.5 * np.sin(tau * 0.25 * t))
    set_joint("HeadYaw", 0.5 * np.sin(tau * 0.10 * t))
    set_joint("HeadPitch", 0.2 * np.sin(tau * 0.13 * t))

    support = np.full(n, "both", dtype=object)
    legs = np.zeros(n, dtype=bool)
    walking = np.zeros(n, dtype=bool)
    steps = []
    for cycle, start in enumerate(np.arange(0.0, duration_s - CYCLE_S + 1e-9, CYCLE_S)):
        stance, free = ("left", "R") if cycle % 2 == 0 else ("right", "L")
        single = (t >= start + 10) & (t < start + 18)
        support[single] = stance
        legs[single] = True
        lift = _smooth_window(t, start + 11.5, start + 16.5, 1.0)
        for joint, amplitude in (("HipPitch", -0.5), ("KneePitch", 1.0), ("AnklePitch", -0.5)):
            name = f"{free}{joint}"
            angles[:, robot.joint_index[name]] += amplitude * lift
        walk_start = start + 22
        walking |= (t >= walk_start) & (t < walk_start + 4.0)
        for k in range(10):
            turn = k >= 8
            steps.append((len(steps), walk_start + 0.4 * k, walk_start + 0.4 * (k + 1),
                          0.0 if turn else 0.04, 0.0, 0.2 if turn else 0.0))
    angles = np.clip(angles, robot.lower_rad, robot.upper_rad)
    mapping = MappingResult(
        joint_names=tuple(robot.joint_names), human_rad=angles, target_rad=angles,
        degenerate=np.zeros(angles.shape, bool), inferred=np.zeros(angles.shape, bool),
        valid=np.ones(n, bool), mapping_us_per_frame=0.0)
    plan = ModePlan(
        motion_loop=np.arange(n), locomotion_loop_start=np.zeros(n, bool),
        foot_height_diff_m=np.zeros(n), requested_support=support, leg_imitation=legs,
        walking=walking, walk_commands=pd.DataFrame(columns=list(WALK_COMMAND_COLUMNS)),
        steps=pd.DataFrame(steps, columns=list(STEP_COLUMNS)))
    return mapping, plan, t


def _per_call_us(function, repeats: int = 300) -> float:
    function()
    started = time.perf_counter()
    for _ in range(repeats):
        function()
    return (time.perf_counter() - started) / repeats * 1e6


def _reference_operands():
    """The reference 12 x 31 matrix and vector (the size of the contact rows)."""
    return np.ones((12, 31)), np.ones(31)


def reference_matvec_us() -> float:
    """Best of five timings of a 12 x 31 matrix-vector product (the size of the contact rows),
    single-threaded BLAS: the machine's speed at the moment of a run."""
    a, x = _reference_operands()
    with _single_threaded_blas():
        return min(_per_call_us(lambda: a @ x, 20000) for _ in range(5))


def reference_product(calls: int):
    """A function that makes ``calls`` calls of the reference product, each as
    :func:`reference_matvec_us` times it (a call of a function computing ``a @ x``), so that its
    time over ``calls`` is the same figure: the machine's speed, timed in turn with other
    measures (under single-threaded BLAS, as they are)."""
    a, x = _reference_operands()

    def product():
        return a @ x

    def products() -> None:
        for _ in range(calls):
            product()

    return products


def _paths(result) -> dict:
    steps = max(result.n_steps, 1)
    return {path: round(result.steps_by_path.get(path, 0) / steps, 4) for path in PATHS}


def _session_figures(result, simulate_s: float) -> dict:
    return {
        "frames": int(len(result.time_s)),
        "balancer_steps": int(result.n_steps),
        "mean_step_us": round(float(result.mean_step_us), 1),
        "simulate_wall_per_step_us": round(simulate_s / max(result.n_steps, 1) * 1e6, 1),
        "share_by_path": _paths(result),
        "schur_solves_per_step": round(result.qp_solves / max(result.n_steps, 1), 3),
        "com_outside_support_steps": int(result.com_outside_support_steps),
        "min_com_margin_m": round(float(np.min(result.com_margin_m)), 5),
        "frames_by_mode": dict(sorted(Counter(map(str, result.mode)).items())),
    }


def _noisy_figures(robot, config) -> dict:
    session, parts = noisy_session()
    runs = []
    for _ in range(REPEATS):
        matvec = reference_matvec_us()
        started = time.perf_counter()
        mapping = map_session(session, robot, config)
        mapped = time.perf_counter()
        plan = plan_modes(session, config)
        planned, cpu_planned = time.perf_counter(), time.process_time()
        result = simulate(robot, mapping, plan, config.balance, frame_times=session.time_s,
                          frame_numbers=session.frame)
        done, cpu_done = time.perf_counter(), time.process_time()
        steps = max(result.n_steps, 1)
        runs.append({"reference_matvec_us": round(matvec, 3),
                     "mean_step_us": round(float(result.mean_step_us), 1),
                     "simulate_wall_per_step_us": round((done - planned) / steps * 1e6, 1),
                     "simulate_cpu_per_step_us": round((cpu_done - cpu_planned) / steps * 1e6,
                                                       1),
                     "mapping_s": round(mapped - started, 3),
                     "modes_s": round(planned - mapped, 3),
                     "simulate_s": round(done - planned, 3),
                     "end_to_end_s": round(done - started, 3)})

    def best_and_median(key: str) -> dict:
        values = [run[key] for run in runs]
        return {"best": min(values), "median": round(statistics.median(values), 3)}

    duration = float(session.time_s[-1] - session.time_s[0])
    return {
        "duration_s": round(duration, 2),
        "parts": len(parts),
        "programs": sorted({program for program, _, _ in parts}),
        **_session_figures(result, runs[-1]["simulate_s"]),
        "runs": runs,
        "mean_step_us_over_runs": best_and_median("mean_step_us"),
        "simulate_wall_per_step_us_over_runs": best_and_median("simulate_wall_per_step_us"),
        "simulate_cpu_per_step_us_over_runs": best_and_median("simulate_cpu_per_step_us"),
        "end_to_end_s_over_runs": best_and_median("end_to_end_s"),
        "reference_matvec_us_over_runs": best_and_median("reference_matvec_us"),
        "faster_than_real_time": round(duration / min(r["end_to_end_s"] for r in runs), 1),
    }


def _qp_figures(robot, config) -> dict:
    """Build + solve at fixed states, by solver path; and one kinematics snapshot."""
    cfg = config.balance
    evaluator = KinematicsEvaluator(robot)
    limits = JointLimits.of(robot, cfg.dt_s)
    angles = robot.initial_joint_angles()
    q = robot.configuration(angles)
    soles = np.array([evaluator.at(q).sole_pose(s)[1] for s in ("left", "right")])
    q = robot.configuration(angles, -soles.mean(axis=0))
    kinematics = evaluator.at(q)
    poses = {side: kinematics.sole_pose(side) for side in ("left", "right")}
    both = support_polygon(robot, ("left", "right"), cfg.support_polygon, poses=poses)
    left = support_polygon(robot, ("left",), cfg.support_polygon, poses=poses)
    arms = np.zeros(robot.n_joints)
    arms[robot.joint_index["LShoulderPitch"]] = -1.0
    arms[robot.joint_index["HeadYaw"]] = 0.5
    clipped = arms.copy()
    clipped[robot.joint_index["LShoulderPitch"]] = -30.0      # beyond its velocity limit
    lean = np.zeros(robot.n_joints)
    lean[robot.joint_index["LHipRoll"]] = 3.0
    lean[robot.joint_index["LAnkleRoll"]] = -3.0

    def step(target, contacts, polygon, method="auto", previous=None):
        qp = build_qp(kinematics, imitation_tasks(target, cfg.base_weight),
                      support_constraints(contacts, polygon, limits, cfg.safety_margin_m))
        return solve_qp(qp, frame=0, time_s=0.0, method=method, previous=previous)

    warm = step(lean, ("left",), left)
    figures = {
        "kinematics_snapshot_us": _per_call_us(lambda: evaluator.at(q)),
        "closed_form_us": _per_call_us(lambda: step(arms, ("left", "right"), both)),
        "clipped_us": _per_call_us(lambda: step(clipped, ("left", "right"), both)),
        "active_set_warm_us": _per_call_us(lambda: step(lean, ("left",), left, previous=warm)),
        "active_set_cold_us": _per_call_us(lambda: step(lean, ("left",), left)),
        "clarabel_us": _per_call_us(lambda: step(lean, ("left",), left, "clarabel"), 50),
        "statuses": [step(arms, ("left", "right"), both).status,
                     step(clipped, ("left", "right"), both).status, warm.status],
    }
    return {k: round(v, 1) if isinstance(v, float) else v for k, v in figures.items()}


def load_reference(src: str | Path, name: str = "imitate_eval_reference"):
    """The package in ``src`` (a folder holding ``imitate_eval/``, or that folder itself),
    imported as ``name`` beside this one (its modules import each other relatively)."""
    folder = Path(src)
    if (folder / "imitate_eval" / "__init__.py").is_file():
        folder = folder / "imitate_eval"
    if not (folder / "__init__.py").is_file():
        raise SystemExit(f"--reference {src}: no imitate_eval package there")
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, folder / "__init__.py",
                                                  submodule_search_locations=[str(folder)])
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def _reference_simulate(reference, config):
    """A ``simulate(mapping, plan, frame_times, frame_numbers)`` of the reference version on its
    own robot (versions up to 74eb212 take the [balance] section as well as the whole Config)."""
    simulate_module = importlib.import_module(f"{reference.__name__}.simulate")
    robot = importlib.import_module(f"{reference.__name__}.robot").load_robot("nao")

    def run_reference(mapping, plan, frame_times, frame_numbers=None):
        return simulate_module.simulate(robot, mapping, plan, config.balance,
                                        frame_times=frame_times, frame_numbers=frame_numbers)
    return run_reference


def _largest_difference(a, b) -> float:
    pairs = [(a.q, b.q), (a.com_m, b.com_m), (a.com_margin_m, b.com_margin_m),
             (a.base_x_m, b.base_x_m), (a.base_y_m, b.base_y_m), (a.base_yaw_rad, b.base_yaw_rad)]
    return max(float(np.abs(np.asarray(x) - np.asarray(y)).max()) for x, y in pairs)


def against_reference(robot, config, reference_src: str) -> dict:
    """This version's simulation against the reference's, alternating in one process."""
    reference = load_reference(reference_src)
    run_reference = _reference_simulate(reference, config)
    noisy, _ = noisy_session()
    sessions = {
        "noisy_10_min": (map_session(noisy, robot, config), plan_modes(noisy, config),
                         noisy.time_s, noisy.frame),
        "smooth_10_min": (*hand_made_session(robot), None),
    }
    figures = {"reference": str(reference_src), "pairs": REFERENCE_REPEATS}
    for name, (mapping, plan, frame_times, frame_numbers) in sessions.items():
        step_us = {"this": [], "reference": []}
        cpu_us = {"this": [], "reference": []}
        difference = 0.0
        for pair in range(REFERENCE_REPEATS):
            order = ("this", "reference") if pair % 2 == 0 else ("reference", "this")
            results = {}
            for which in order:
                started = time.process_time()
                if which == "this":
                    results[which] = simulate(robot, mapping, plan, config.balance,
                                              frame_times=frame_times,
                                              frame_numbers=frame_numbers)
                else:
                    results[which] = run_reference(mapping, plan, frame_times, frame_numbers)
                cpu = time.process_time() - started
                step_us[which].append(round(float(results[which].mean_step_us), 2))
                cpu_us[which].append(round(cpu / results[which].n_steps * 1e6, 2))
            difference = max(difference, _largest_difference(results["this"],
                                                             results["reference"]))

        def median_ratio(values: dict) -> float:
            ratios = [a / b for a, b in zip(values["this"], values["reference"], strict=True)]
            return round(statistics.median(ratios), 4)

        figures[name] = {
            "this_mean_step_us": step_us["this"],
            "reference_mean_step_us": step_us["reference"],
            "this_median_us": round(statistics.median(step_us["this"]), 2),
            "reference_median_us": round(statistics.median(step_us["reference"]), 2),
            "median_ratio_this_over_reference": median_ratio(step_us),
            "this_cpu_us_per_step": cpu_us["this"],
            "reference_cpu_us_per_step": cpu_us["reference"],
            "median_cpu_ratio_this_over_reference": median_ratio(cpu_us),
            "largest_output_difference": difference,
        }
    return figures


def run() -> dict:
    robot = load_robot("nao")
    config = Config()
    results: dict = {"dt_s": config.balance.dt_s, "target_mean_step_us": 100.0}
    results["noisy_session"] = _noisy_figures(robot, config)

    mapping, plan, t = hand_made_session(robot)
    matvec = reference_matvec_us()
    started = time.perf_counter()
    result = simulate(robot, mapping, plan, config.balance, frame_times=t)
    wall = time.perf_counter() - started
    results["smooth_session"] = {"duration_s": float(t[-1] - t[0]),
                                 "reference_matvec_us": round(matvec, 3),
                                 **_session_figures(result, wall),
                                 "simulate_s": round(wall, 3)}

    with _single_threaded_blas():
        results["qp"] = _qp_figures(robot, config)
    results["reference_matvec_us"] = round(reference_matvec_us(), 3)
    reference_src = os.environ.get("IMITATE_EVAL_REFERENCE")
    if reference_src:
        results["against_reference"] = against_reference(robot, config, reference_src)
    return results


if __name__ == "__main__":
    import json

    print(json.dumps(run(), indent=2))
