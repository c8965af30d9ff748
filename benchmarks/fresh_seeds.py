"""GA-LVVJ's error against the truth on noisy sessions of fresh seeds (docs/compare.md).

Run: ``python benchmarks/fresh_seeds.py [--seeds 100,101,102,103]``. The shipped sessions
(``datasets/synthetic``) are one noise draw per program and shape; the defaults must not be
tuned to that draw. This synthesizes the same 12 programs and shapes with other seeds and
prints, per arm and leg joint, the mean |target - true| (rad) over the frames from 2 s on (the
evaluation's ``max_settle_s``) of every session, for ``galvvj`` (default settings), ``galvvj``
without the arm shrinkage, and ``single-torso``; then the lag the arm shrinkage adds per arm
joint: the regression of its change to the targets on the true angular velocity over the
frames moving faster than 0.2 rad/s (a lag L changes a target by -L times the velocity).
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

from imitate_eval.config import Config
from imitate_eval.mapping import GALVVJ_JOINTS, map_session
from imitate_eval.pipeline import angle_error
from imitate_eval.robot import load_robot
from imitate_eval.synth import synthesize

SESSIONS = [("experiment1", s) for s in ("average", "broad", "short", "slim", "tall")] + \
    [("walk", s) for s in ("average", "tall")] + \
    [("wave", s) for s in ("average", "broad", "short", "slim", "tall")]
SETTLE_S = 2.0
MOVING_RAD_S = 0.2


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default="100,101,102,103")
    seeds = [int(s) for s in parser.parse_args().seeds.split(",")]
    robot = load_robot("nao")
    default = Config()
    off = dataclasses.replace(default, mapping=dataclasses.replace(default.mapping,
                                                                   arm_shrinkage=False))
    variants = {"galvvj": (default, "segmented"), "galvvj, no arm shrinkage": (off, "segmented"),
                "single-torso": (default, "single")}
    errors = {v: {j: [] for j in GALVVJ_JOINTS} for v in variants}
    change = {j: [] for j in GALVVJ_JOINTS}
    speed = {j: [] for j in GALVVJ_JOINTS}
    for seed in seeds:
        for program, shape in SESSIONS:
            session = synthesize(program, shape, seed=seed).session
            rows = session.time_s >= session.time_s[0] + SETTLE_S
            targets = {}
            for name, (config, torso) in variants.items():
                result = map_session(session, robot, config, torso=torso)
                names = list(result.joint_names)
                targets[name] = {j: result.target_rad[:, names.index(j)] for j in GALVVJ_JOINTS}
                for j in GALVVJ_JOINTS:
                    error = angle_error(targets[name][j], session.truth_rad[j])
                    errors[name][j].append(error[rows])
            for j in GALVVJ_JOINTS:
                v = np.gradient(session.truth_rad[j], session.time_s)
                moving = rows & (np.abs(v) > MOVING_RAD_S)
                change[j].append((targets["galvvj"][j] - targets["galvvj, no arm shrinkage"][j])
                                 [moving])
                speed[j].append(v[moving])
    print(f"{len(seeds) * len(SESSIONS)} sessions (seeds {', '.join(map(str, seeds))}), "
          f"mean |target - true| (rad) from {SETTLE_S:g} s on")
    print("| joint | " + " | ".join(f"`{v}`" for v in variants) + " |")
    print("|---|" + "---|" * len(variants))
    for j in GALVVJ_JOINTS:
        cells = [float(np.mean(np.concatenate(errors[v][j]))) for v in variants]
        print(f"| {j} | " + " | ".join(f"{c:.4f}" for c in cells) + " |")
    print("\nlag the arm shrinkage adds (ms), frames moving faster than "
          f"{MOVING_RAD_S} rad/s:")
    for j in GALVVJ_JOINTS:
        if "Shoulder" in j or "Elbow" in j:
            c, v = np.concatenate(change[j]), np.concatenate(speed[j])
            print(f"  {j}: {-np.sum(c * v) / np.sum(v * v) * 1000:.1f} ms over {v.size} frames")


if __name__ == "__main__":
    main()
