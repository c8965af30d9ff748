"""GA-LVVJ mapping speed: one frame at a time (``FrameMapper``), the batch, and Python loops.

``frame_mapper_figures()`` maps a shipped noisy session frame by frame through
:class:`imitate_eval.mapping.FrameMapper` as a live loop would (each frame's points, tracking
states, hand states and face angles; the targets into one array), with the default filters and
with ``temporal_filter = "none"``, and the same session through ``map_session``: microseconds
per frame and the largest difference between the two. The one-frame passes are timed in
``FRAME_ROUNDS`` rounds spread over ``FRAME_WINDOW_S`` seconds (the fastest and the median
reported), ``map_session`` as the fastest of ``BATCH_PASSES`` runs.

``run()`` also poses 100,000 random frames inside NAO's limits (synth.pose_points, non-rigid
torso, random body orientation) and times :func:`imitate_eval.mapping.galvvj_angles` with the
per-frame formulas (``PER_FRAME_RULES``: independent poses have no history) on all of them
(the first call, then the best of five), and a plain per-frame implementation (``math`` on
3-tuples, one frame at a time) on a subset. It reports microseconds per frame, their ratio and
the largest disagreement between the two. The paper reports 0.033 ms per frame for its mapping
(Section 7.1.1).
"""

from __future__ import annotations

import math
import time

import numpy as np

from imitate_eval.mapping import CANONICAL_INDEX, GALVVJ_JOINTS, PER_FRAME_RULES, galvvj_angles
from imitate_eval.skeleton import JOINT_INDEX
from imitate_eval.synth import pose_points

N_FRAMES = 100_000
N_LOOP_FRAMES = 5_000

# NAO H25 V5 ranges (facts sheet §1.3), shrunk by 0.05 rad to stay off the singular poses.
_RANGES = {
    "ShoulderPitch": (-2.03, 2.03), "LShoulderRoll": (-0.26, 1.27), "RShoulderRoll": (-1.27, 0.26),
    "ElbowYaw": (-2.03, 2.03), "LElbowRoll": (-1.49, -0.09), "RElbowRoll": (0.09, 1.49),
    "LHipRoll": (-0.33, 0.74), "RHipRoll": (-0.74, 0.33), "HipPitch": (-1.48, 0.43),
    "KneePitch": (-0.04, 2.06),
}


def _frames(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    angles = {}
    for name in GALVVJ_JOINTS:
        low, high = _RANGES.get(name) or _RANGES[name[1:]]
        angles[name] = rng.uniform(low, high, n)
    yaw = rng.uniform(-np.pi, np.pi, n)
    c, s = np.cos(yaw), np.sin(yaw)
    rotation = np.zeros((n, 3, 3))
    rotation[:, 0, 0], rotation[:, 0, 1], rotation[:, 1, 0], rotation[:, 1, 1] = c, -s, s, c
    rotation[:, 2, 2] = 1.0
    return pose_points(angles, "average", torso_twist_rad=rng.uniform(-0.3, 0.3, (n, 3)),
                       root_rotation=rotation)


# ---------------------------------------------------------------------------------------------
# The same maths, one frame at a time, plain Python.

def _sub(a, b):
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _scale(a, k):
    return (a[0] * k, a[1] * k, a[2] * k)


def _unit(a):
    return _scale(a, 1.0 / math.sqrt(_dot(a, a)))


def _frame(z_vec, side_vec, sign):
    z = _unit(z_vec)
    x = _scale(_unit(_cross(side_vec, z_vec)), sign)
    return x, _cross(z, x), z


def _angles_one_frame(p) -> dict[str, float]:
    """GA-LVVJ for one frame of named points (no holds: the poses are regular)."""
    out = {}
    spine_upper = _sub(p["SpineShoulder"], p["SpineMid"])
    spine_lower = _sub(p["SpineMid"], p["SpineBase"])
    for prefix, side, s in (("L", "Left", 1.0), ("R", "Right", -1.0)):
        ux_ax, uy_ax, uz_ax = _frame(spine_upper, _sub(p["Shoulder" + side],
                                                       p["SpineShoulder"]), s)
        arm = _sub(p["Elbow" + side], p["Shoulder" + side])
        ux, uy, uz = _dot(arm, ux_ax), _dot(arm, uy_ax), _dot(arm, uz_ax)
        h = math.sqrt(ux * ux + uz * uz)
        out[prefix + "ShoulderPitch"] = math.atan2(-uz, ux)
        out[prefix + "ShoulderRoll"] = math.atan2(uy, h)
        x_ua = _unit(arm)
        z_ua = _scale(_sub(_scale(uz_ax, ux), _scale(ux_ax, uz)), 1.0 / h)
        y_ua = _cross(z_ua, x_ua)
        fore = _sub(p["Wrist" + side], p["Elbow" + side])
        fx, fy, fz = _dot(fore, x_ua), _dot(fore, y_ua), _dot(fore, z_ua)
        out[prefix + "ElbowYaw"] = math.atan2(-s * fz, -s * fy)
        out[prefix + "ElbowRoll"] = -s * math.atan2(math.sqrt(fy * fy + fz * fz), fx)

        lx_ax, ly_ax, lz_ax = _frame(spine_lower, _sub(p["Hip" + side], p["SpineBase"]), s)
        thigh = _sub(p["Knee" + side], p["Hip" + side])
        dx, dy, dz = _dot(thigh, lx_ax), _dot(thigh, ly_ax), _dot(thigh, lz_ax)
        d_yz = math.sqrt(dy * dy + dz * dz)
        out[prefix + "HipRoll"] = math.atan2(dy, -dz)
        out[prefix + "HipPitch"] = -math.atan2(dx, d_yz)
        z_th = _scale(_unit(thigh), -1.0)
        y_th = _scale(_sub(_scale(lz_ax, dy), _scale(ly_ax, dz)), 1.0 / d_yz)
        x_th = _cross(y_th, z_th)
        tibia = _sub(p["Ankle" + side], p["Knee" + side])
        out[prefix + "KneePitch"] = math.atan2(-_dot(tibia, x_th), -_dot(tibia, z_th))
    return out


def _loop(points_m: np.ndarray) -> np.ndarray:
    names = list(JOINT_INDEX)
    result = np.empty((len(points_m), len(GALVVJ_JOINTS)))
    for f, frame in enumerate(points_m.tolist()):
        p = dict(zip(names, frame, strict=True))
        angles = _angles_one_frame(p)
        result[f] = [angles[name] for name in GALVVJ_JOINTS]
    return result


def _best_of(function, repeats: int) -> float:
    best = math.inf
    for _ in range(repeats):
        started = time.perf_counter()
        function()
        best = min(best, time.perf_counter() - started)
    return best


#: Passes over the session for the per-frame figures; the fastest is kept (the least disturbed
#: by other processes on a shared machine).
#: Rounds of the one-frame figures, spread evenly over ``FRAME_WINDOW_S`` seconds of wall time.
#: The machines this runs on are shared: measured on one, everything it runs (this step, a plain
#: Python loop, the reference product) takes up to 3.7 times as long for seconds to a minute
#: at a time. Rounds spread over a minute sample its uncontended stretches; the fastest round
#: is what the step itself costs, the median what a loop on the busy machine saw (Python's
#: timeit takes the minimum for the same reason: slower repeats are other processes' doing).
FRAME_ROUNDS = 60
FRAME_WINDOW_S = 60.0
#: Runs of ``map_session`` on the session (the batch path's figure: the fastest).
BATCH_PASSES = 20
FRAME_SESSION = "wave_average"
#: Calls of the reference product per round of :func:`frame_mapper_figures`.
REFERENCE_CALLS = 2000


def _frame_session():
    """A shipped noisy session (or the same program synthesised where datasets/ is absent)."""
    from pathlib import Path

    from imitate_eval.ingest import read_session
    from imitate_eval.synth import synthesize

    folder = Path(__file__).resolve().parents[1] / "datasets" / "synthetic"
    path = folder / f"{FRAME_SESSION}.parquet"
    if path.exists():
        return read_session(path)
    return synthesize("wave", "average", seed=3).session


def frame_mapper_figures(rounds: int = FRAME_ROUNDS, window_s: float = FRAME_WINDOW_S) -> dict:
    """``FrameMapper.map_frame`` one frame at a time, as a live loop calls it (points, tracking
    states, hand states and face angles of each frame, the targets written into one array),
    against ``map_session`` on the same frames: microseconds per frame and the largest
    difference between the two (they run the same compiled step).

    The one-frame passes (both settings), the plain Python formulas and the machine's reference
    product (``bench_balance.reference_product``, a 12 x 31 matrix-vector product) are timed
    in turn within each of ``rounds`` rounds, one pass of each a round, the rounds started
    evenly over ``window_s`` seconds: a machine that slows down for a while (a shared host)
    slows the measures of a round alike. Each measure's fastest round and its median are
    reported; the reference's say how fast the machine ran."""
    from bench_balance import reference_product

    from imitate_eval.config import Config, MappingConfig
    from imitate_eval.mapping import FrameMapper, map_session
    from imitate_eval.robot import load_robot

    robot = load_robot("nao")
    session = _frame_session()
    n = session.n_frames
    points = np.ascontiguousarray(session.points_m)
    states = np.ascontiguousarray(session.joint_state)
    hands = np.ascontiguousarray(session.hand_state)
    face = (None if session.face_angles_rad is None
            else np.ascontiguousarray(session.face_angles_rad))
    times = [float(t) for t in session.time_s]
    # Each frame's arrays exist before the timed loop, as a sensor delivers them: what is
    # timed is the calls (and the loop around them), not the slicing of a session array.
    calls = [(points[k], times[k], states[k], hands[k], None if face is None else face[k])
             for k in range(n)]
    figures: dict = {"session": FRAME_SESSION, "frames": int(n), "rounds": rounds,
                     "window_s": window_s}
    timed = {}
    for label, config in (("default", Config()),
                          ("none", Config(mapping=MappingConfig(temporal_filter="none")))):
        batch = map_session(session, robot, config)
        mapper = FrameMapper(robot, config)
        out = np.empty(len(mapper.joint_names))
        mapped = np.empty((n, len(out)))

        def one_pass(mapper=mapper, out=out) -> None:
            mapper.reset()
            for p, t, state, hand, face_k in calls:
                mapper.map_frame(p, t, joint_state=state, hand_state=hand,
                                 face_angles_rad=face_k, out=out)

        mapper.reset()
        for k, (p, t, state, hand, face_k) in enumerate(calls):
            mapped[k] = mapper.map_frame(p, t, joint_state=state, hand_state=hand,
                                         face_angles_rad=face_k, out=out)
        one_pass()      # untimed: the call's compiled specialisation is loaded
        timed[label] = one_pass
        batch_us = min(map_session(session, robot, config).mapping_us_per_frame
                       for _ in range(BATCH_PASSES))
        figures[label] = {
            "map_session_us_per_frame": round(batch_us, 2),
            "max_difference_rad": float(np.max(np.abs(mapped - batch.target_rad))),
        }
    # The plain per-frame formulas in numpy-free Python on the same frames (no template, no
    # limb fit, no continuity, no robot side: the cheapest faithful Python of GA-LVVJ's maths).
    names = list(JOINT_INDEX)
    frames = [dict(zip(names, frame, strict=True)) for frame in points.tolist()]

    def python_pass() -> None:
        for p in frames:
            _angles_one_frame(p)

    timed["python"] = python_pass
    timed["reference"] = reference_product(REFERENCE_CALLS)
    seconds = _spread_rounds(timed, rounds, window_s)
    fastest = {name: min(values) for name, values in seconds.items()}
    median = {name: float(np.median(values)) for name, values in seconds.items()}
    for label in ("default", "none"):
        figures[label]["frame_mapper_us_per_frame"] = round(1e6 * fastest[label] / n, 2)
        figures[label]["frame_mapper_median_us_per_frame"] = round(1e6 * median[label] / n, 2)
    figures["python_plain_formulas_us_per_frame"] = round(1e6 * fastest["python"] / n, 2)
    figures["python_plain_formulas_median_us_per_frame"] = round(1e6 * median["python"] / n, 2)
    figures["reference_matvec_us"] = round(1e6 * fastest["reference"] / REFERENCE_CALLS, 3)
    figures["reference_matvec_median_us"] = round(1e6 * median["reference"] / REFERENCE_CALLS,
                                                  3)
    figures["target_us_per_frame"] = 5.0
    return figures


def _spread_rounds(timed: dict, rounds: int, window_s: float) -> dict[str, list[float]]:
    """``{name: [seconds of each round]}``: each function of ``timed`` called once a round, in
    turn, round k started ``k * window_s / rounds`` seconds after the first (sleeping between)."""
    from imitate_eval.simulate import _single_threaded_blas

    seconds: dict[str, list[float]] = {name: [] for name in timed}
    first = time.perf_counter()
    with _single_threaded_blas():
        for k in range(rounds):
            time.sleep(max(first + k * window_s / rounds - time.perf_counter(), 0.0))
            for name, function in timed.items():
                started = time.perf_counter()
                function()
                seconds[name].append(time.perf_counter() - started)
    return seconds


def run() -> dict:
    per_frame = frame_mapper_figures()
    default, none = per_frame["default"], per_frame["none"]
    print(f"FrameMapper.map_frame, fastest (median) of {per_frame['rounds']} rounds over "
          f"{per_frame['window_s']:.0f} s: {default['frame_mapper_us_per_frame']:.2f} "
          f"({default['frame_mapper_median_us_per_frame']:.2f}) us/frame with the default "
          f"filters, {none['frame_mapper_us_per_frame']:.2f} "
          f"({none['frame_mapper_median_us_per_frame']:.2f}) with temporal_filter = none; "
          f"plain formulas in Python {per_frame['python_plain_formulas_us_per_frame']:.1f} "
          f"({per_frame['python_plain_formulas_median_us_per_frame']:.1f}); the reference "
          f"12 x 31 product {per_frame['reference_matvec_us']:.2f} "
          f"({per_frame['reference_matvec_median_us']:.2f}) us in the same rounds")
    print(f"map_session {default['map_session_us_per_frame']:.2f} us/frame (fastest of "
          f"{BATCH_PASSES}), largest difference from map_frame "
          f"{default['max_difference_rad']:.1e} rad")
    # Independent random poses, one per frame: the per-frame formulas (temporal_filter =
    # "none"), which the plain Python loop implements too.
    points = _frames(N_FRAMES)

    def batch(frames):
        return galvvj_angles(frames, rules=PER_FRAME_RULES)

    batch(points[:1000])  # imports and small allocations out of the way
    first_s = _best_of(lambda: batch(points), 1)  # what one pipeline run sees
    vector_s = _best_of(lambda: batch(points), 5)  # steady state
    subset = points[:N_LOOP_FRAMES]
    loop_s = _best_of(lambda: _loop(subset), 1)
    vectorised = batch(subset).angles_rad[:, [CANONICAL_INDEX[j] for j in GALVVJ_JOINTS]]
    disagreement = float(np.max(np.abs(vectorised - _loop(subset))))
    first_us = 1e6 * first_s / N_FRAMES
    vector_us = 1e6 * vector_s / N_FRAMES
    loop_us = 1e6 * loop_s / N_LOOP_FRAMES
    figures = {
        "frames": N_FRAMES,
        "vectorised_first_call_us_per_frame": round(first_us, 4),
        "vectorised_us_per_frame": round(vector_us, 4),
        "loop_frames": N_LOOP_FRAMES,
        "loop_us_per_frame": round(loop_us, 2),
        "speedup_vs_loop": round(loop_us / vector_us, 1),
        "max_disagreement_rad": disagreement,
        "paper_us_per_frame": 33.0,
        "per_frame": per_frame,
    }
    print(f"galvvj_angles (per-frame formulas, batch): {vector_us:.3f} us/frame on {N_FRAMES} "
          f"frames (first call "
          f"{first_us:.3f}); per-frame Python {loop_us:.1f} us/frame; ratio "
          f"{loop_us / vector_us:.0f}x; max disagreement {disagreement:.1e} rad")
    return figures


if __name__ == "__main__":
    run()
