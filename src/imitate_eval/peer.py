"""A simple one-frame Kinect-to-NAO mapper of the public kind, for comparison (``peer``).

Public Kinect-to-NAO teleoperation scripts map each frame on its own: one torso frame from the
shoulder line and the spine, each link vector expressed in it, and NAO's angles read from those
vectors by undoing the chain's rotations one after the other (pitch, then roll; the forearm
turned back by both, then yaw and roll). This module is such a mapper, written independently of
:mod:`imitate_eval.mapping_kernels` with numpy over all frames:

* torso frame: y along ShoulderRight -> ShoulderLeft, x = unit(y x (SpineShoulder - SpineBase))
  (forward), z = x x y (up); the same frame for both arms and both legs;
* upper arm u = Elbow - Shoulder: ShoulderPitch ``atan2(-u_z, u_x)``, ShoulderRoll
  ``atan2(u_y, hypot(u_x, u_z))``; forearm f = Wrist - Elbow turned back,
  ``f' = R_z(roll)^T R_y(pitch)^T f``: ElbowYaw ``atan2(-s f'_z, -s f'_y)``, ElbowRoll
  ``-s acos(u . f / |u| |f|)`` (s = +1 left, -1 right);
* thigh d = Knee - Hip: HipRoll ``atan2(d_y, -d_z)``, HipPitch ``-asin(d_x / |d|)``; KneePitch
  ``acos(d . t / |d| |t|)`` with the tibia t = Ankle - Knee (a bend, never negative);
* a frame where a point the angle needs is missing keeps the angle's last value (the initial
  posture before the first); nothing else carries over from frame to frame: no conditioning, no
  continuity, no template, no filter.

The robot's targets are these 14 angles clamped to its limits, the ankles by GA-LVVJ's rule on
them (AnklePitch = -(HipPitch + KneePitch), AnkleRoll = -HipRoll), and head, wrists and hands as
GA-LVVJ maps them (:func:`imitate_eval.ik.targets_with`), so that ``compare`` sets the peer
against the other variants joint by joint.
"""

from __future__ import annotations

import time

import numpy as np

from .config import Config
from .mapping import GALVVJ_JOINTS, INITIAL_POSTURE_RAD, MappingResult, _hold, map_session
from .skeleton import JOINT_INDEX


def _points(points_m: np.ndarray, name: str) -> np.ndarray:
    return points_m[:, JOINT_INDEX[name]]


def _unit(v: np.ndarray) -> np.ndarray:
    with np.errstate(invalid="ignore", divide="ignore"):
        return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The angle between the rows of ``a`` and ``b`` (``acos`` of the normalised dot)."""
    with np.errstate(invalid="ignore", divide="ignore"):
        c = np.einsum("ni,ni->n", a, b) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
    return np.arccos(np.clip(c, -1.0, 1.0))


def peer_angles(points_m: np.ndarray) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """The peer's 14 angles of every frame (canonical NAO names) and where each was held.

    Args:
        points_m: ``(n, 25, 3)`` Kinect camera-space metres, NaN where a point is not used.
    """
    y = _unit(_points(points_m, "ShoulderLeft") - _points(points_m, "ShoulderRight"))
    x = _unit(np.cross(y, _points(points_m, "SpineShoulder") - _points(points_m, "SpineBase")))
    z = np.cross(x, y)
    torso = np.stack([x, y, z], axis=1)          # rows: the frame's axes in camera coordinates

    def local(tip: str, base: str) -> np.ndarray:
        return np.einsum("nij,nj->ni", torso, _points(points_m, tip) - _points(points_m, base))

    angles: dict[str, np.ndarray] = {}
    for prefix, side, s in (("L", "Left", 1.0), ("R", "Right", -1.0)):
        u = local(f"Elbow{side}", f"Shoulder{side}")
        f = local(f"Wrist{side}", f"Elbow{side}")
        pitch = np.arctan2(-u[:, 2], u[:, 0])
        roll = np.arctan2(u[:, 1], np.hypot(u[:, 0], u[:, 2]))
        cp, sp, cr, sr = np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
        gx, gz = cp * f[:, 0] - sp * f[:, 2], sp * f[:, 0] + cp * f[:, 2]   # R_y(pitch)^T f
        fy = -sr * gx + cr * f[:, 1]                                        # R_z(roll)^T
        angles[f"{prefix}ShoulderPitch"] = pitch
        angles[f"{prefix}ShoulderRoll"] = roll
        angles[f"{prefix}ElbowYaw"] = np.arctan2(-s * gz, -s * fy)
        angles[f"{prefix}ElbowRoll"] = -s * _between(u, f)
        d = local(f"Knee{side}", f"Hip{side}")
        t = local(f"Ankle{side}", f"Knee{side}")
        with np.errstate(invalid="ignore", divide="ignore"):
            angles[f"{prefix}HipPitch"] = -np.arcsin(np.clip(d[:, 0] / np.linalg.norm(d, axis=1),
                                                             -1.0, 1.0))
        angles[f"{prefix}HipRoll"] = np.arctan2(d[:, 1], -d[:, 2])
        angles[f"{prefix}KneePitch"] = _between(d, t)
    held: dict[str, np.ndarray] = {}
    for name in GALVVJ_JOINTS:
        angles[name], held[name] = _hold(angles[name], np.isfinite(angles[name]),
                                         INITIAL_POSTURE_RAD[name])
    return angles, held


def map_session_peer(session, robot, config: Config | None = None) -> MappingResult:
    """Map a session with the peer; the same result type as GA-LVVJ's mapping.

    ``human_rad``, ``inferred`` and ``valid`` are GA-LVVJ's (the human reference is the same for
    every variant); ``mapping_us_per_frame`` times the peer's own angles and targets.
    """
    from .ik import targets_with

    config = Config() if config is None else config
    reference = map_session(session, robot, config)
    started = time.perf_counter()
    usable = session.tracked
    if config.mapping.inferred_policy == "hold":
        usable = usable & ~session.inferred
    angles, held = peer_angles(np.where(usable[:, :, None], session.points_m, np.nan))
    target, degenerate = targets_with(reference, robot, angles, held)
    elapsed = time.perf_counter() - started
    n = session.n_frames
    return MappingResult(
        joint_names=reference.joint_names, human_rad=reference.human_rad, target_rad=target,
        degenerate=degenerate, inferred=reference.inferred, valid=reference.valid,
        mapping_us_per_frame=1e6 * elapsed / n if n else 0.0)
