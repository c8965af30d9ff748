"""Per-frame cost of GA-LVVJ against the numerical-IK baseline, on the same frames, in one run.

The paper (Section 7.1.1) reports 0.033 ms per frame for GA-LVVJ and 1.04 ms for a numerical IK
solver (its ref. 21), a ratio of about 31. Both mappings here run on the same synthetic
demonstrator with Kinect-like noise; each is timed ``repeats`` times and the fastest run is kept
(the least disturbed by other processes). GA-LVVJ's time is ``map_session`` (the batch: one
compiled pass over the session) divided by its frames, and ``FrameMapper.map_frame`` called one
frame at a time, as a real-time loop would (each frame's arrays made before the loop, the fastest of
``FRAME_REPEATS`` passes after one untimed); the IK's is its target construction and solve loop
(see ``imitate_eval.ik.map_session_ik``), sequential either way (each frame warm-starts the
next).
"""

from __future__ import annotations

import time

import numpy as np

#: Passes of the one-frame-at-a-time loop (each a few milliseconds), the fastest kept.
FRAME_REPEATS = 20


def run(repeats: int = 3) -> dict:
    from imitate_eval.ik import IKSettings, build_ik_model, ik_targets, map_session_ik, solve_ik
    from imitate_eval.mapping import FrameMapper, map_session
    from imitate_eval.robot import load_robot
    from imitate_eval.synth import synthesize

    robot = load_robot("nao")
    session = synthesize("experiment1", "average", seed=0, noise=True).session
    n = session.n_frames
    map_session(session, robot)  # warm caches and imports before timing

    galvvj_us, ik_us = [], []
    for _ in range(repeats):
        started = time.perf_counter()
        map_session(session, robot)
        galvvj_us.append(1e6 * (time.perf_counter() - started) / n)
        ik_us.append(map_session_ik(session, robot).mapping_us_per_frame)

    settings = IKSettings()
    ik_model = build_ik_model(robot, settings)
    points_m = np.where(session.tracked[:, :, None], session.points_m, np.nan)
    targets_m, _ = ik_targets(points_m, ik_model)
    solution = solve_ik(targets_m, ik_model, settings)
    error_mm = 1e3 * solution.position_error_m
    # A real-time system maps one frame as it arrives: the per-frame mapper, as a live loop
    # calls it (each frame's points and tracking states, the targets into one array).
    # Each frame's arrays exist before the timed loop, as a sensor delivers them; a first pass
    # loads this call's compiled specialisation (tracking states, no hands or face) outside the
    # timing, and a pass costs milliseconds, so it is timed FRAME_REPEATS times.
    mapper = FrameMapper(robot)
    out = np.empty(len(mapper.joint_names))
    points = np.ascontiguousarray(session.points_m)
    states = np.ascontiguousarray(session.joint_state)
    calls = [(points[i], float(session.time_s[i]), states[i]) for i in range(n)]
    one_at_a_time_us = []
    for _ in range(1 + FRAME_REPEATS):
        mapper.reset()
        started = time.perf_counter()
        for p, t, state in calls:
            mapper.map_frame(p, t, joint_state=state, out=out)
        one_at_a_time_us.append(1e6 * (time.perf_counter() - started) / n)
    one_at_a_time_us = one_at_a_time_us[1:]
    galvvj, ik, single = min(galvvj_us), min(ik_us), min(one_at_a_time_us)
    return {
        "session": "experiment1 average, noise on",
        "frames": int(n),
        "repeats": repeats,
        "one_frame_at_a_time_repeats": FRAME_REPEATS,
        "galvvj_us_per_frame": round(galvvj, 2),
        "ik_us_per_frame": round(ik, 1),
        "ik_over_galvvj": round(ik / galvvj, 1),
        "galvvj_one_frame_at_a_time_us_per_frame": round(single, 1),
        "ik_over_galvvj_one_frame_at_a_time": round(ik / single, 1),
        "paper_ik_over_galvvj": round(1.04 / 0.033, 1),
        "ik_solver": settings.solver,
        "ik_max_iterations": settings.max_iterations,
        "ik_mean_iterations": round(float(solution.iterations.mean()), 2),
        "ik_us_per_iteration": round(1e6 * solution.seconds / int(solution.iterations.sum()), 1),
        "ik_keypoint_error_mm_median": round(float(np.median(error_mm)), 3),
        "ik_keypoint_error_mm_p95": round(float(np.percentile(error_mm, 95)), 3),
    }


if __name__ == "__main__":
    import json

    print(json.dumps(run(), indent=2))
