"""Where one frame's time goes in ``FrameMapper.map_frame`` (NAO, the shipped noisy session).

Not a ``bench_*`` module (``nox -s bench`` does not run it): ``python
benchmarks/profile_frame_step.py`` prints microseconds per frame, thread CPU time (time the
process is descheduled on a shared machine is not counted), the fastest of ``ROUNDS`` rounds of
``PASSES`` passes over the session:

* the compiled step cut after each of its parts (:func:`_staged`: the same calls as
  ``limb_kernels.robot_frame_step``, in a compiled loop, so that no call from Python is timed),
  each part's cost the difference from the cut before;
* the whole step in a compiled loop with parts switched off by their parameters;
* a call from Python of an empty compiled function with ``robot_frame_step``'s arguments, and
  ``map_frame`` itself, as a live loop calls it (what the step costs beyond its arithmetic).
* ``bench_balance``'s reference 12 x 31 matrix-vector product, in the same rounds (us a call):
  how fast the machine ran, for comparing runs of other days.
"""

from __future__ import annotations

import math
import time

import numpy as np
from numba import njit

from imitate_eval import limb_kernels as lk
from imitate_eval import mapping_kernels as mk
from imitate_eval.config import Config, MappingConfig
from imitate_eval.kernel_views import as_rows, borrowed
from imitate_eval.mapping import FrameMapper
from imitate_eval.robot import load_robot
from imitate_eval.simulate import _single_threaded_blas

PASSES = 200
ROUNDS = 7
PARTS = ("context views", "tracking states", "torso template and shrinkage", "segment frames",
         "limb fit and leg plane", "arms", "legs", "head, waist, state", "robot side (targets)")


@njit(cache=True, error_model="numpy")
def _staged(points, t, joint_state, hand_state, face, floats, ints, out, stop):
    """``robot_frame_step`` (shape checks left out; its arguments borrowed as it borrows them)
    up to part ``stop`` of :data:`PARTS`."""
    points, floats, ints, out = borrowed(points), borrowed(floats), borrowed(ints), borrowed(out)
    (canon, kind, periodic, link_a, link_b, joint_links, limited, held, params, max_jump,
     turn_rad, sign, offset, lower, upper, spec, state, tstate, angles, weights, frames,
     human, scratch, o) = lk.unpack_robot_context(floats, ints)
    if stop == 0:
        return
    p = mk.usable_points(points, joint_state, ints[4] != 0,
                         as_rows(floats[o:o + 3 * mk.N_POINTS], mk.N_POINTS, 3))
    if stop == 1:
        return
    variant = ints[0]
    for i in range(lk.N_ROLES):
        angles[i] = 0.0
        weights[i] = 1.0
    q = mk._torso_points(p, t, params, state, variant, scratch[:mk.N_POINTS])
    if stop == 2:
        return
    lu, ru, ll, rl, head = mk._segment_frames(q, variant, params[mk.P_DEGENERATE], state)
    if stop == 3:
        return
    pl = mk._limb_points(p, q, t, variant, params, state, scratch[mk.N_POINTS:], ll[0], rl[0])
    if stop == 4:
        return
    parents = (lu, ru, ll, rl)
    for block in range(2):
        lk._limb(pl, parents[block], spec[block], block, params, state, angles, weights, frames)
    if stop == 5:
        return
    for block in range(2, 4):
        lk._limb(pl, parents[block], spec[block], block, params, state, angles, weights, frames)
    if stop == 6:
        return
    lk._head_and_waist(p, spec, head, ll, rl, params, state, angles, weights)
    if stop == 7:
        return
    mk.frame_targets(angles, p, face, hand_state, canon, sign, offset, lower, upper, kind,
                     periodic, link_a, link_b, joint_links, max_jump, turn_rad, tstate, human,
                     out, limited, held)


@njit(cache=True, error_model="numpy")
def _passes(points, times, states, hands, face, floats0, ints, out, stop, passes):
    """``passes`` passes over the frames from a fresh state; ``stop < 0``: the whole step."""
    for _ in range(passes):
        floats = floats0.copy()
        for k in range(points.shape[0]):
            if stop < 0:
                lk.robot_frame_step(points[k], times[k], states[k], hands[k], face[k], floats,
                                    ints, out)
            else:
                _staged(points[k], times[k], states[k], hands[k], face[k], floats, ints, out,
                        stop)


@njit(cache=True)
def _empty(points, t, joint_state, hand_state, face, floats, ints, out):
    return True


def _fastest_us(measures: dict, n_frames: int) -> dict:
    """``{name: us per frame}`` of ``{name: (function(passes), passes)}``, each the fastest of
    :data:`ROUNDS` rounds, the measures taken in turn within each round (a disturbance on a
    shared machine then hits all of them alike)."""
    for function, _ in measures.values():
        function(1)
    best = dict.fromkeys(measures, math.inf)
    for _ in range(ROUNDS):
        for name, (function, passes) in measures.items():
            started = time.thread_time()
            function(passes)
            best[name] = min(best[name], (time.thread_time() - started) / passes)
    return {name: 1e6 * seconds / n_frames for name, seconds in best.items()}


def main() -> None:
    import os
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_balance import reference_product
    from bench_mapping import _frame_session

    session = _frame_session()
    n = session.n_frames
    points = np.ascontiguousarray(session.points_m)
    states = np.ascontiguousarray(session.joint_state)
    hands = np.ascontiguousarray(session.hand_state)
    face = np.ascontiguousarray(session.face_angles_rad)
    times = np.ascontiguousarray(session.time_s, dtype=np.float64)
    robot = load_robot("nao")
    print(f"{n} frames, load average {os.getloadavg()[0]:.2f}; us per frame, thread CPU time")
    for label, config in (("default", Config()),
                          ("none", Config(mapping=MappingConfig(temporal_filter="none")))):
        mapper = FrameMapper(robot, config)
        out = np.empty(len(mapper.joint_names))
        floats0, ints = mapper._floats.copy(), mapper._ints

        def compiled(stop, floats=floats0, ints=ints, out=out):
            return (lambda passes: _passes(points, times, states, hands, face, floats, ints, out,
                                           stop, passes), PASSES)

        measures = {"whole": compiled(-1)}
        for stop, part in enumerate(PARTS):
            measures[part] = compiled(stop)
        if label == "default":
            for name, off in (("no leg plane", ("P_LEG_PLANE",)), ("no limb fit", ("P_LIMB",)),
                              ("no limb fit, no shrinkage", ("P_LIMB", "P_SHRINK")),
                              ("no limb fit, shrinkage, template",
                               ("P_LIMB", "P_SHRINK", "P_TEMPLATE"))):
                f = floats0.copy()
                for key in off:
                    f[getattr(mk, key)] = 0.0
                measures["whole step, " + name] = compiled(-1, floats=f)
        calls = list(zip(points, times.tolist(), states, hands, face, strict=True))

        def empty_pass(passes, floats=mapper._floats, ints=ints, out=out, calls=calls):
            for _ in range(passes):
                for p, t, s, h, fa in calls:
                    _empty(p, t, s, h, fa, floats, ints, out)

        def mapper_pass(passes, mapper=mapper, out=out, calls=calls):
            for _ in range(passes):
                mapper.reset()
                for p, t, s, h, fa in calls:
                    mapper.map_frame(p, t, joint_state=s, hand_state=h, face_angles_rad=fa,
                                     out=out)

        measures["empty compiled call from Python, the same arguments"] = (empty_pass, 30)
        measures["FrameMapper.map_frame in a Python loop"] = (mapper_pass, 30)
        # bench_balance's reference product, n calls a pass: its figure below is us per call,
        # the machine's speed in these rounds.
        product = reference_product(n)

        def reference_pass(passes, product=product):
            for _ in range(passes):
                product()

        measures["reference 12 x 31 product (us a call)"] = (reference_pass, 10)
        with _single_threaded_blas():
            us = _fastest_us(measures, n)
        print(f"[{label}] the compiled step in a compiled loop: {us.pop('whole'):.2f}")
        before = 0.0
        for part in PARTS:
            cut = us.pop(part)
            print(f"    {part:52s} {cut - before:6.2f}")
            before = cut
        for name, value in us.items():
            print(f"    {name:52s} {value:6.2f}")


if __name__ == "__main__":
    main()
