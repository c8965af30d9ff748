"""How well SpineShoulder is estimated from the other joints, on real Kinect v2 recordings.

Run: ``python benchmarks/spine_shoulder_estimate.py``. Recordings that lack SpineShoulder (the
20-joint ExerciseCheck records) get it from the layout's derived joint
(``layouts.SPINE_SHOULDER_FROM_SPINE``); this script measures that choice on the recordings of
``datasets/real/``, which have all 25 joints, and prints (``docs/session-format.md`` quotes it):

1. Candidate estimators, each an affine combination of joints (weights summing to 1), fitted by
   least squares on the frames where SpineShoulder and every joint a candidate uses are tracked
   (state 2): the distance from Kinect's own SpineShoulder, cm, **leave one recording out** (the
   weights fitted on the other recordings, measured on this one), pooled over all frames: mean,
   95th percentile, maximum, and the weights fitted on all recordings.
2. Where Kinect's SpineShoulder lies: its distance from the shoulders' midpoint, and its place
   along the Neck->SpineMid line (t, from Neck) and off it.
3. The shipped estimate (its rounded weights): the same distance per recording.
4. GA-LVVJ through the estimate: every recording mapped (NAO, default configuration) once as it
   is and once with SpineShoulder replaced by the estimate, state 1 (inferred), as the importer
   writes it (``layouts.to_kinect_v2`` of a layout without SpineShoulder); the differences of the
   mapping's angles (``human_rad``, before the robot's limits) over the frames valid in both,
   per joint: mean and maximum |difference|, rad. Joints whose angles do not move are left out.
   Once with the default torso-template filter, once without a temporal filter (the bare
   GA-LVVJ equations).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from imitate_eval.config import Config
from imitate_eval.ingest import read_session
from imitate_eval.layouts import SPINE_SHOULDER_FROM_SPINE, SkeletonLayout, to_kinect_v2
from imitate_eval.mapping import map_session
from imitate_eval.robot import load_robot
from imitate_eval.session import Session
from imitate_eval.skeleton import JOINT_INDEX, KINECT_JOINTS, TrackingState

REAL = Path(__file__).resolve().parents[1] / "datasets" / "real"
RECORDINGS = (REAL / "labanotation" / "Ges01_wavehand.csv",
              REAL / "labanotation" / "Ges04_comehere.csv",
              REAL / "labanotation" / "joints.csv",
              REAL / "kinectron" / "recorded_skeleton.json")

#: Candidates: the joints of each affine combination. The first is the base point; the weights of
#: the others are fitted (the base's is 1 minus their sum). An empty fit: fixed weights.
CANDIDATES: dict[str, tuple[str, ...]] = {
    "Neck + t (SpineMid - Neck)": ("Neck", "SpineMid"),
    "Neck, SpineMid, the shoulders": ("Neck", "SpineMid", "ShoulderLeft", "ShoulderRight"),
    "Neck, SpineMid, SpineBase (shipped)": ("Neck", "SpineMid", "SpineBase"),
    "Neck, SpineMid, SpineBase, Head": ("Neck", "SpineMid", "SpineBase", "Head"),
}
SS = JOINT_INDEX["SpineShoulder"]
#: The layout of a recording without SpineShoulder (all other joints, their states kept as
#: confidence levels), so that the estimate goes through the importer's own conversion.
WITHOUT_SS = SkeletonLayout(
    name="Kinect v2 without SpineShoulder",
    joints=tuple(n for n in KINECT_JOINTS if n != "SpineShoulder"),
    kinect_source={n: n for n in KINECT_JOINTS if n != "SpineShoulder"},
    state_of_confidence=tuple(TrackingState))


def tracked_frames(session: Session, joints: tuple[str, ...]) -> np.ndarray:
    """``(m, 25, 3)`` points of the frames where SpineShoulder and ``joints`` are tracked."""
    index = [SS] + [JOINT_INDEX[n] for n in joints]
    ok = (session.joint_state[:, index] == TrackingState.TRACKED).all(axis=1)
    return session.points_m[ok]


def fit(point_sets: list[np.ndarray], joints: tuple[str, ...]) -> np.ndarray:
    """Weights of ``joints[1:]`` (the base ``joints[0]`` gets 1 minus their sum), least squares
    over all frames and coordinates of ``point_sets``."""
    base = JOINT_INDEX[joints[0]]
    a = np.concatenate([np.stack([(p[:, JOINT_INDEX[n]] - p[:, base]).ravel() for n in joints[1:]],
                                 axis=1) for p in point_sets])
    b = np.concatenate([(p[:, SS] - p[:, base]).ravel() for p in point_sets])
    return np.linalg.lstsq(a, b, rcond=None)[0]


def estimate(points: np.ndarray, joints: tuple[str, ...], w: np.ndarray) -> np.ndarray:
    base = points[:, JOINT_INDEX[joints[0]]]
    return base + sum(wk * (points[:, JOINT_INDEX[n]] - base)
                      for wk, n in zip(w, joints[1:], strict=True))


def error_cm(points: np.ndarray, guess: np.ndarray) -> np.ndarray:
    return 100 * np.linalg.norm(guess - points[:, SS], axis=1)


def stats(errors: np.ndarray) -> str:
    return (f"{errors.mean():.2f} | {np.percentile(errors, 95):.2f} | {errors.max():.2f} | "
            f"{errors.size}")


def with_estimate(session: Session) -> Session:
    """The session with SpineShoulder replaced by the layout's estimate, as an importer of a
    recording without SpineShoulder writes it."""
    keep = [JOINT_INDEX[n] for n in WITHOUT_SS.joints]
    points, state = to_kinect_v2(WITHOUT_SS, session.points_m[:, keep],
                                 session.joint_state[:, keep])
    return dataclasses.replace(session, points_m=points, joint_state=state)


def main() -> None:
    sessions = {path.name: read_session(path) for path in RECORDINGS}
    print("## Candidates, leave one recording out (cm from Kinect's SpineShoulder)\n")
    print("| estimate | mean | 95th percentile | max | frames | weights fitted on all |")
    print("|---|---|---|---|---|---|")
    midpoint = [error_cm(p, 0.5 * (p[:, JOINT_INDEX["ShoulderLeft"]]
                                   + p[:, JOINT_INDEX["ShoulderRight"]]))
                for p in (tracked_frames(s, ("ShoulderLeft", "ShoulderRight"))
                          for s in sessions.values())]
    print(f"| midpoint of the shoulders | {stats(np.concatenate(midpoint))} | (none fitted) |")
    for label, joints in CANDIDATES.items():
        sets = [tracked_frames(s, joints) for s in sessions.values()]
        held_out = [error_cm(p, estimate(p, joints, fit(sets[:k] + sets[k + 1:], joints)))
                    for k, p in enumerate(sets)]
        w = fit(sets, joints)
        shown = ", ".join(f"{n} {x:+.4f}" for n, x in
                          zip(joints, np.concatenate([[1 - w.sum()], w]), strict=True))
        print(f"| {label} | {stats(np.concatenate(held_out))} | {shown} |")

    print("\n## Where Kinect's SpineShoulder lies (means over the tracked frames)\n")
    print("| recording | from the shoulders' midpoint, cm | t along Neck->SpineMid | "
          "off that line, cm |")
    print("|---|---|---|---|")
    for name, session in sessions.items():
        p = tracked_frames(session, ("Neck", "SpineMid", "ShoulderLeft", "ShoulderRight"))
        neck, mid = p[:, JOINT_INDEX["Neck"]], p[:, JOINT_INDEX["SpineMid"]]
        middle = 0.5 * (p[:, JOINT_INDEX["ShoulderLeft"]] + p[:, JOINT_INDEX["ShoulderRight"]])
        line = mid - neck
        t = ((p[:, SS] - neck) * line).sum(axis=1) / (line * line).sum(axis=1)
        off = p[:, SS] - neck - t[:, None] * line
        print(f"| {name} | {error_cm(p, middle).mean():.2f} | {t.mean():.4f} | "
              f"{100 * np.linalg.norm(off, axis=1).mean():.2f} |")

    derived = SPINE_SHOULDER_FROM_SPINE
    joints = tuple(derived.weights)
    print(f"\n## The shipped estimate, {dict(derived.weights)} (cm)\n")
    print("| recording | mean | 95th percentile | max | frames |")
    print("|---|---|---|---|---|")
    pooled = []
    for name, session in sessions.items():
        p = tracked_frames(session, joints)
        guess = sum(w * p[:, JOINT_INDEX[n]] for n, w in derived.weights.items())
        pooled.append(error_cm(p, guess))
        print(f"| {name} | {stats(pooled[-1])} |")
    print(f"| all | {stats(np.concatenate(pooled))} |")

    robot = load_robot("nao")
    for temporal_filter in ("torso-template", "none"):
        config = Config()
        config = dataclasses.replace(config, mapping=dataclasses.replace(
            config.mapping, temporal_filter=temporal_filter))
        print(f"\n## GA-LVVJ angles with the estimate against Kinect's SpineShoulder (rad), "
              f"temporal_filter = {temporal_filter!r}\n")
        angle_table(sessions, robot, config)


def angle_table(sessions: dict[str, Session], robot, config: Config) -> None:
    names: tuple[str, ...] = ()
    rows = []
    for name, session in sessions.items():
        a = map_session(session, robot, config)
        b = map_session(with_estimate(session), robot, config)
        both = a.valid & b.valid
        rows.append((name, int(both.sum()), np.abs(a.human_rad[both] - b.human_rad[both])))
        names = a.joint_names
    moved = [k for k in range(len(names)) if max(r[2][:, k].max() for r in rows) > 0]
    print("| recording (mean / max) | frames | " + " | ".join(names[k] for k in moved) + " |")
    print("|---|---|" + "---|" * len(moved))
    every = np.concatenate([r[2] for r in rows])
    for name, n_both, diff in [*rows, ("all", every.shape[0], every)]:
        print(f"| {name} | {n_both} | "
              + " | ".join(f"{diff[:, k].mean():.4f} / {diff[:, k].max():.4f}" for k in moved)
              + " |")

if __name__ == "__main__":
    main()
