"""Synthetic demonstrators: Kinect v2 sessions posed from known NAO joint angles.

:func:`pose_points` is the forward model of :func:`imitate_eval.mapping.galvvj_angles`: an ideal
skeleton whose virtual joints sit exactly on NAO's joint axes in the torso-segment frames of the
mapping, posed with NAO's own joint chains (upper arm ``R_y(ShoulderPitch) R_z(ShoulderRoll)
e_x``, forearm ``R_x(ElbowYaw) R_z(ElbowRoll) e_x``, thigh ``R_x(HipRoll) R_y(HipPitch) (-e_z)``,
tibia ``R_y(KneePitch) (-e_z)``, head ``R_z(HeadYaw) R_y(HeadPitch) e_z``). The torso is not
rigid: the upper torso twists and leans relative to the lower torso, the shoulders sit ahead of
the spine line and are not level, the hips sit ahead of SpineBase, so the four torso frames of the
paper (Figure 4) all differ. Frames here are built analytically from those parameters, not from
the points, so the round trip through the mapping is a real check of both.

:func:`synthesize` turns a motion program (``experiment1``, ``walk``, ``wave``) and a body shape
into a :class:`~imitate_eval.session.Session` with its ground truth (``truth_rad``: every angle
GA-LVVJ decides plus the head angles) and the known events of the program. The world frame is the
floor frame of the demonstrator's starting pose (x forward, y left, z up, origin on the floor below
SpineBase); the Kinect stands in front, about 2.5 m away, 0.8 m above the floor. Legs on the floor
are solved analytically (3 joints for the 3 coordinates of the ankle), so support feet stay
exactly planted. Noise (optional, seeded) imitates Kinect v2 data: jitter on every point, one-frame
leaping errors, runs of inferred points with extra noise, short runs of lost points, noisy face
angles and hand states that drop out. See docs/mapping.md.
"""

from __future__ import annotations

import dataclasses
import math
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .errors import ImitateEvalError
from .mapping import GALVVJ_JOINTS, HEAD_JOINTS, INITIAL_POSTURE_RAD
from .session import Session, make_session
from .skeleton import JOINT_INDEX, N_JOINTS, HandState, TrackingState

PROGRAMS: tuple[str, ...] = ("experiment1", "walk", "wave")

#: Joints a pose is made of (GA-LVVJ's and the head's); others keep the initial posture.
POSE_JOINTS: tuple[str, ...] = GALVVJ_JOINTS + HEAD_JOINTS


@dataclass(frozen=True)
class BodyShape:
    """Segment lengths and torso asymmetries of one demonstrator (metres).

    The Kinect points are joint centres: ``spine_lower_m`` is SpineBase->SpineMid,
    ``spine_upper_m`` SpineMid->SpineShoulder, ``neck_m`` SpineShoulder->Neck, ``head_m``
    Neck->Head. Shoulders sit ``shoulder_half_width_m`` to each side of SpineShoulder,
    ``shoulder_drop_m`` below it and ``shoulder_forward_m`` ahead of it (rounded shoulders, which
    tilts the left and right upper-torso frames apart); the left one ``shoulder_tilt_m`` higher
    than the right. Hips likewise around SpineBase. ``tempo`` stretches the program's timing
    (a slower demonstrator has ``tempo > 1``).
    """

    name: str
    upper_arm_m: float
    forearm_m: float
    hand_m: float
    thigh_m: float
    tibia_m: float
    spine_lower_m: float
    spine_upper_m: float
    neck_m: float
    head_m: float
    shoulder_half_width_m: float
    shoulder_drop_m: float
    shoulder_forward_m: float
    shoulder_tilt_m: float
    hip_half_width_m: float
    hip_drop_m: float
    hip_forward_m: float
    foot_m: float
    ankle_height_m: float
    tempo: float = 1.0

    @property
    def leg_m(self) -> float:
        return self.thigh_m + self.tibia_m

    def scaled(self, factor: float, name: str | None = None) -> BodyShape:
        """The same body, every length times ``factor``."""
        lengths = {f.name: getattr(self, f.name) * factor for f in dataclasses.fields(self)
                   if f.name.endswith("_m")}
        return dataclasses.replace(self, name=name or self.name, **lengths)


_AVERAGE = BodyShape(
    name="average", upper_arm_m=0.29, forearm_m=0.25, hand_m=0.08, thigh_m=0.42, tibia_m=0.40,
    spine_lower_m=0.26, spine_upper_m=0.22, neck_m=0.08, head_m=0.14,
    shoulder_half_width_m=0.17, shoulder_drop_m=0.04, shoulder_forward_m=0.015,
    shoulder_tilt_m=0.012, hip_half_width_m=0.08, hip_drop_m=0.04, hip_forward_m=0.01,
    foot_m=0.15, ankle_height_m=0.08, tempo=1.0,
)

#: Demonstrators of different build (the paper tested five body shapes, Section 7.1.5).
BODY_SHAPES: dict[str, BodyShape] = {
    "average": _AVERAGE,
    "tall": dataclasses.replace(_AVERAGE.scaled(1.12, "tall"), tempo=1.15,
                                shoulder_tilt_m=-0.01, hip_forward_m=-0.012),
    "short": dataclasses.replace(_AVERAGE.scaled(0.86, "short"), tempo=0.9,
                                 shoulder_forward_m=0.02, hip_forward_m=0.015),
    "broad": dataclasses.replace(_AVERAGE, name="broad", shoulder_half_width_m=0.21,
                                 hip_half_width_m=0.105, spine_upper_m=0.24,
                                 shoulder_forward_m=0.03, shoulder_tilt_m=0.02, tempo=1.05),
    "slim": dataclasses.replace(_AVERAGE, name="slim", shoulder_half_width_m=0.145,
                                hip_half_width_m=0.07, upper_arm_m=0.30, forearm_m=0.265,
                                thigh_m=0.44, tibia_m=0.42, shoulder_forward_m=0.005,
                                shoulder_tilt_m=-0.015, tempo=0.95),
}


@dataclass(frozen=True)
class CameraPlacement:
    """Where the Kinect stands, in the floor frame of the demonstrator's starting pose.

    The sensor is ``distance_m`` ahead of the demonstrator and ``lateral_m`` to their left,
    ``height_m`` above the floor, looking back at them; ``yaw_rad`` turns it about the vertical
    (counterclockwise seen from above) and ``pitch_rad`` tilts it (positive: looking up).
    """

    distance_m: float = 2.5
    height_m: float = 0.8
    lateral_m: float = 0.0
    yaw_rad: float = 0.0
    pitch_rad: float = 0.0

    def camera_axes_world(self) -> np.ndarray:
        """``(3, 3)`` columns = camera x, y, z axes in the world (floor) frame."""
        # Level and facing the demonstrator: camera +x = world -y (the sensor's left is the
        # demonstrator's right), +y = world up, +z = world -x (out of the sensor, towards them).
        facing = np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
        return _rot_z(np.array(self.yaw_rad)) @ facing @ _rot_x(np.array(-self.pitch_rad))

    def world_to_camera(self, points_world_m: np.ndarray) -> np.ndarray:
        """Kinect camera coordinates of world points ``(..., 3)``."""
        origin = np.array([self.distance_m, self.lateral_m, self.height_m])
        return (np.asarray(points_world_m) - origin) @ self.camera_axes_world()

    @classmethod
    def random(cls, rng: np.random.Generator) -> CameraPlacement:
        """A plausible placement: 2-3 m away, 0.6-1.0 m high, turned and tilted a little."""
        return cls(distance_m=float(rng.uniform(2.0, 3.0)), height_m=float(rng.uniform(0.6, 1.0)),
                   lateral_m=float(rng.uniform(-0.4, 0.4)), yaw_rad=float(rng.uniform(-0.3, 0.3)),
                   pitch_rad=float(rng.uniform(-0.1, 0.1)))


@dataclass(frozen=True)
class SynthResult:
    """A synthetic session and what is known about it.

    ``events`` (JSON-able): ``program``, ``shape``, ``fps``, ``n_frames``, ``camera``, ``phases``
    (list of ``{"name", "start_frame", "end_frame"}``, end exclusive) and per program:
    experiment1 ``left_foot_lift_frame`` (first frame the left foot leaves the floor),
    ``left_foot_above_h0_frame`` (first frame the left ankle is more than 5 cm above its
    standing height), ``max_left_foot_lift_m``; walk ``steps`` (``{"foot", "lift_frame",
    "land_frame"}``), ``displacement_m`` ([dx, dy] of SpineBase in the starting human base frame:
    x forward, y left), ``turn_rad`` (counterclockwise seen from above positive, eq. 27);
    wave ``wave_count``, ``wave_period_s``. ``noise`` holds the noise settings and counts.
    """

    session: Session
    events: dict[str, Any] = field(default_factory=dict)


# ---------------------------------------------------------------------------------------------
# Rotations over frames: angles (n,) -> (n, 3, 3).

def _rot_x(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(c), np.zeros_like(c)
    return np.moveaxis(np.array([[o, z, z], [z, c, -s], [z, s, c]]), (0, 1), (-2, -1))


def _rot_y(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(c), np.zeros_like(c)
    return np.moveaxis(np.array([[c, z, s], [z, o, z], [-s, z, c]]), (0, 1), (-2, -1))


def _rot_z(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(c), np.zeros_like(c)
    return np.moveaxis(np.array([[c, -s, z], [s, c, z], [z, z, o]]), (0, 1), (-2, -1))


def _apply(rotation: np.ndarray, local: Sequence[float] | np.ndarray) -> np.ndarray:
    """``rotation (n, 3, 3) @ local`` for a fixed ``(3,)`` or per-frame ``(n, 3)`` vector."""
    return np.einsum("nij,nj->ni", rotation, np.broadcast_to(local, rotation.shape[:2]))


@dataclass(frozen=True)
class _Torso:
    """World geometry of the torso for ``n`` frames (positions (n, 3), frames (n, 3, 3))."""

    spine_base: np.ndarray
    spine_mid: np.ndarray
    spine_shoulder: np.ndarray
    upper: np.ndarray  # upper torso, before the per-side tilt of the shoulder normal
    shoulder: dict[float, np.ndarray]  # side sign -> shoulder point
    hip: dict[float, np.ndarray]
    upper_frame: dict[float, np.ndarray]  # the mapping's LUT / RUT frames (eqs. 2-3)
    lower_frame: dict[float, np.ndarray]  # LLT / RLT (eqs. 15-16)
    head_frame: np.ndarray  # mean of the two upper frames
    lower: np.ndarray | None = None  # the lower torso's axes (the root rotation)


def _torso(shape: BodyShape, root_position_m: np.ndarray, root_rotation: np.ndarray,
           twist_rad: np.ndarray, relative: np.ndarray | None = None) -> _Torso:
    """Place the non-rigid torso: the lower torso at the root, the upper one twisted on it.

    ``twist_rad (n, 3)``: the upper torso's yaw about the lower spine, forward lean and side lean
    (``R_upper = R_lower R_z(yaw) R_y(lean) R_x(side)``), rotating about SpineMid;
    ``relative (n, 3, 3)``, where given, is that rotation itself (a robot's waist).
    """
    lower = root_rotation
    spine_mid = root_position_m + shape.spine_lower_m * lower[:, :, 2]
    if relative is None:
        relative = _rot_z(twist_rad[:, 0]) @ _rot_y(twist_rad[:, 1]) @ _rot_x(twist_rad[:, 2])
    upper = lower @ relative
    spine_shoulder = spine_mid + shape.spine_upper_m * upper[:, :, 2]
    shoulders, hips, upper_frames, lower_frames = {}, {}, {}, {}
    turn = {}
    for s in (1.0, -1.0):
        shoulders[s] = spine_shoulder + _apply(upper, (
            shape.shoulder_forward_m, s * shape.shoulder_half_width_m,
            -shape.shoulder_drop_m + 0.5 * s * shape.shoulder_tilt_m))
        hips[s] = root_position_m + _apply(lower, (
            shape.hip_forward_m, s * shape.hip_half_width_m, -shape.hip_drop_m))
        # x = unit(s (V_2-S x z)) = R (w, -s f, 0) / |.| for a shoulder at R (f, s w, h): a
        # rotation about z by atan2(-s f, w). The same for the hips in the lower torso.
        turn[s] = math.atan2(-s * shape.shoulder_forward_m, shape.shoulder_half_width_m)
        upper_frames[s] = upper @ _rot_z(np.full(len(upper), turn[s]))
        lower_frames[s] = lower @ _rot_z(np.full(len(lower), math.atan2(
            -s * shape.hip_forward_m, shape.hip_half_width_m)))
    head = upper @ _rot_z(np.full(len(upper), 0.5 * (turn[1.0] + turn[-1.0])))
    return _Torso(root_position_m, spine_mid, spine_shoulder, upper, shoulders, hips,
                  upper_frames, lower_frames, head, lower)


def _broadcast_inputs(angles_by_joint: Mapping[str, Any], n: int | None = None
                      ) -> tuple[int, dict[str, np.ndarray]]:
    unknown = sorted(set(angles_by_joint) - set(POSE_JOINTS))
    if unknown:
        raise ValueError(f"pose_points: joints {unknown} are not posed (known: {POSE_JOINTS})")
    arrays = {name: np.atleast_1d(np.asarray(v, dtype=np.float64))
              for name, v in angles_by_joint.items()}
    if n is None:
        n = max([len(a) for a in arrays.values()] + [1])
    angles = {}
    for name in POSE_JOINTS:
        value = arrays.get(name, np.array([INITIAL_POSTURE_RAD[name]]))
        angles[name] = np.broadcast_to(value, (n,)).astype(np.float64)
    return n, angles


def _per_frame(value: Any, n: int, tail: tuple[int, ...]) -> np.ndarray:
    array = np.asarray(value, dtype=np.float64)
    return np.broadcast_to(array, (n,) + tail).astype(np.float64)


def standing_root_height_m(shape: BodyShape, reach: float = 0.993) -> float:
    """SpineBase height above the floor, both legs under the hips at ``reach`` of their length."""
    return shape.ankle_height_m + reach * shape.leg_m + shape.hip_drop_m


def _nao_directions(angles: dict[str, np.ndarray], torso: _Torso) -> dict[str, np.ndarray]:
    """The world directions of the skeleton's segments posed with NAO's joint chains
    (:func:`_place_points`)."""
    out = {"Head": _apply(torso.head_frame @ _rot_z(angles["HeadYaw"])
                          @ _rot_y(angles["HeadPitch"]), (0.0, 0.0, 1.0))}
    for s, prefix in ((1.0, "L"), (-1.0, "R")):
        upper_arm = (torso.upper_frame[s] @ _rot_y(angles[f"{prefix}ShoulderPitch"])
                     @ _rot_z(angles[f"{prefix}ShoulderRoll"]))
        forearm = (upper_arm @ _rot_x(angles[f"{prefix}ElbowYaw"])
                   @ _rot_z(angles[f"{prefix}ElbowRoll"]))
        thigh = (torso.lower_frame[s] @ _rot_x(angles[f"{prefix}HipRoll"])
                 @ _rot_y(angles[f"{prefix}HipPitch"]))
        tibia = thigh @ _rot_y(angles[f"{prefix}KneePitch"])
        out[f"{prefix}UpperArm"] = upper_arm[:, :, 0]
        out[f"{prefix}LowerArm"] = forearm[:, :, 0]
        out[f"{prefix}Palm"] = forearm[:, :, 2]
        out[f"{prefix}Thigh"] = -thigh[:, :, 2]
        out[f"{prefix}Tibia"] = -tibia[:, :, 2]
    return out


def _place_points(directions: dict[str, np.ndarray], shape: BodyShape, torso: _Torso,
                  foot_yaw_rad: np.ndarray | None) -> np.ndarray:
    """``(n, 25, 3)`` world points of a skeleton whose segments point along ``directions``
    (world unit vectors: ``Head``, and per side ``UpperArm``, ``LowerArm``, ``Thigh``,
    ``Tibia`` and ``Palm``, a direction across the forearm for the thumb)."""
    n = len(torso.spine_base)
    points = np.zeros((n, N_JOINTS, 3))

    def put(name: str, value: np.ndarray) -> None:
        points[:, JOINT_INDEX[name]] = value

    put("SpineBase", torso.spine_base)
    put("SpineMid", torso.spine_mid)
    put("SpineShoulder", torso.spine_shoulder)
    neck = torso.spine_shoulder + shape.neck_m * torso.head_frame[:, :, 2]
    put("Neck", neck)
    put("Head", neck + shape.head_m * directions["Head"])
    for s, prefix, side in ((1.0, "L", "Left"), (-1.0, "R", "Right")):
        shoulder = torso.shoulder[s]
        forearm = directions[f"{prefix}LowerArm"]
        elbow = shoulder + shape.upper_arm_m * directions[f"{prefix}UpperArm"]
        wrist = elbow + shape.forearm_m * forearm
        put(f"Shoulder{side}", shoulder)
        put(f"Elbow{side}", elbow)
        put(f"Wrist{side}", wrist)
        # The hand continues the forearm (WristYaw is fixed, paper Section 7); the thumb sits to
        # the side of the palm. Neither point enters the angle equations.
        put(f"Hand{side}", wrist + shape.hand_m * forearm)
        put(f"HandTip{side}", wrist + 1.8 * shape.hand_m * forearm)
        put(f"Thumb{side}", wrist + (0.6 * shape.hand_m * forearm
                                     + 0.45 * shape.hand_m * directions[f"{prefix}Palm"]))
        hip = torso.hip[s]
        knee = hip + shape.thigh_m * directions[f"{prefix}Thigh"]
        ankle = knee + shape.tibia_m * directions[f"{prefix}Tibia"]
        put(f"Hip{side}", hip)
        put(f"Knee{side}", knee)
        put(f"Ankle{side}", ankle)
        if foot_yaw_rad is None:
            forward = torso.lower_frame[s][:, :, 0].copy()
            forward[:, 2] = 0.0
            forward /= np.linalg.norm(forward, axis=1, keepdims=True)
        else:
            yaw = foot_yaw_rad[:, 0 if s > 0 else 1]
            forward = np.stack((np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)), axis=1)
        # Kinect's foot point lies ahead of the ankle, near the floor.
        put(f"Foot{side}", ankle + shape.foot_m * forward
            - np.array([0.0, 0.0, 0.75 * shape.ankle_height_m]))
    return points


def _pose_world(angles: dict[str, np.ndarray], shape: BodyShape, torso: _Torso,
                foot_yaw_rad: np.ndarray | None) -> np.ndarray:
    """``(n, 25, 3)`` world points of a skeleton posed with NAO joint angles."""
    return _place_points(_nao_directions(angles, torso), shape, torso, foot_yaw_rad)


def pose_points(angles_by_joint: Mapping[str, Any], shape: BodyShape | str = "average", *,
                torso_twist_rad: Any = (0.0, 0.0, 0.0), root_position_m: Any = None,
                root_rotation: Any = None, foot_yaw_rad: Any = None,
                camera: CameraPlacement | None = None) -> np.ndarray:
    """Kinect points of a skeleton posed with NAO joint angles: the inverse of ``galvvj_angles``.

    Args:
        angles_by_joint: NAO joint name -> ``(n,)`` or scalar radians, for any of
            :data:`POSE_JOINTS`; the others keep the paper's initial posture (arms down).
        shape: a :class:`BodyShape` or a name in :data:`BODY_SHAPES`.
        torso_twist_rad: ``(3,)`` or ``(n, 3)``: the upper torso's yaw, forward lean and side
            lean relative to the lower torso (``R_z R_y R_x``).
        root_position_m: ``(3,)`` or ``(n, 3)`` SpineBase in the world (floor) frame; default
            straight above the origin at standing height.
        root_rotation: ``(3, 3)`` or ``(n, 3, 3)`` lower-torso axes in the world frame
            (columns x forward, y left, z up); default identity (facing the camera).
        foot_yaw_rad: ``(n, 2)`` world yaw of the left and right foot (decides the Foot points
            only); default: each foot along its lower-torso heading.
        camera: the Kinect placement (default :class:`CameraPlacement`).

    Returns:
        ``(n, 25, 3)`` Kinect camera-space metres, SDK joint order.
    """
    shape = BODY_SHAPES[shape] if isinstance(shape, str) else shape
    camera = CameraPlacement() if camera is None else camera
    lengths = [np.shape(torso_twist_rad)[0] if np.ndim(torso_twist_rad) == 2 else 1,
               np.shape(root_position_m)[0] if np.ndim(root_position_m) == 2 else 1,
               np.shape(root_rotation)[0] if np.ndim(root_rotation) == 3 else 1,
               np.shape(foot_yaw_rad)[0] if np.ndim(foot_yaw_rad) == 2 else 1]
    lengths += [np.size(v) for v in angles_by_joint.values()]
    n, angles = _broadcast_inputs(angles_by_joint, max(lengths))
    twist = _per_frame(torso_twist_rad, n, (3,))
    if root_position_m is None:
        root_position_m = (0.0, 0.0, standing_root_height_m(shape))
    root = _per_frame(root_position_m, n, (3,))
    rotation = _per_frame(np.eye(3) if root_rotation is None else root_rotation, n, (3, 3))
    feet = None if foot_yaw_rad is None else _per_frame(foot_yaw_rad, n, (2,))
    world = _pose_world(angles, shape, _torso(shape, root, rotation, twist), feet)
    return camera.world_to_camera(world)


# ---------------------------------------------------------------------------------------------
# A demonstrator posed by a robot's own joint angles (``synth --robot``).

def truth_roles(robot) -> tuple[str, ...]:
    """The roles a robot-posed demonstrator's ground truth holds: every role GA-LVVJ decides
    from link vectors on this robot (``limbs.decided_roles``) and its head's."""
    from .limbs import decided_roles

    head = tuple(r for r in robot.structure.head if r is not None)
    return tuple(r for r in decided_roles(robot.structure) if r in robot.roles) + head


def robot_segment_directions(robot, joint_angles_rad: np.ndarray
                             ) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Where a robot's links point, each in the frame of the link it hangs from, by Pinocchio's
    forward kinematics (not by the mapping's formulas).

    Args:
        robot: a loaded :class:`~imitate_eval.robot.Robot`.
        joint_angles_rad: ``(n, n_joints)`` its joint angles.

    Returns:
        ``(directions, waist)``: link -> ``(n, 3)`` unit vectors in body axes (x forward,
        y left, z up) of the upper arms and forearms in the ``Torso`` link frame, the thighs and
        tibias in the ``Pelvis`` one (the robot's link vectors, ``Robot.link_axes``), ``Head``
        posed with the head's yaw joint at 0 (the Kinect's Head point does not move with a yaw,
        which face tracking gives), and per side a ``Palm`` direction across the forearm; and
        ``waist (n, 3, 3)``, the ``Torso`` frame's rotation on the ``Pelvis`` one (the identity
        on a robot without a waist).
    """
    angles = np.atleast_2d(np.asarray(joint_angles_rad, dtype=float))
    q = np.stack([robot.configuration(a) for a in angles])
    rotations = robot.link_rotations_batch(q, mothers=True)
    torso, pelvis = rotations["Torso"], rotations["Pelvis"]
    out = {}
    for side in "LR":
        for link, mother in (("UpperArm", torso), ("LowerArm", torso), ("Thigh", pelvis),
                             ("Tibia", pelvis)):
            name = f"{side}{link}"
            relative = np.einsum("nji,njk->nik", mother, rotations[name])
            out[name] = relative @ robot.link_axes[name]
            if link == "LowerArm":
                axis = robot.link_axes[name]
                across = np.cross(axis, (0.0, 1.0, 0.0) if abs(axis[1]) < 0.9 else (1.0, 0, 0))
                out[f"{side}Palm"] = relative @ (across / np.linalg.norm(across))
    yaw_role = robot.structure.head[0]
    if yaw_role is not None:
        still = angles.copy()
        still[:, robot.joint_index[robot.roles[yaw_role]]] = 0.0
        head = robot.link_rotations_batch(np.stack([robot.configuration(a) for a in still]),
                                          mothers=True)
        head_relative = np.einsum("nji,njk->nik", head["Torso"], head["Head"])
    else:
        head_relative = np.einsum("nji,njk->nik", torso, rotations["Head"])
    out["Head"] = head_relative @ robot.link_axes["Head"]
    return out, np.einsum("nji,njk->nik", pelvis, torso)


def _robot_world(robot, joint_angles_rad: np.ndarray, shape: BodyShape, root_m: np.ndarray,
                 root_rotation: np.ndarray, foot_yaw_rad: np.ndarray | None
                 ) -> tuple[np.ndarray, _Torso]:
    directions, waist = robot_segment_directions(robot, joint_angles_rad)
    n = len(root_m)
    torso = _torso(shape, root_m, root_rotation, np.zeros((n, 3)), relative=waist)
    world = {"Head": _apply(torso.head_frame, directions["Head"])}
    for s, prefix in ((1.0, "L"), (-1.0, "R")):
        for link in ("UpperArm", "LowerArm", "Palm"):
            world[f"{prefix}{link}"] = _apply(torso.upper_frame[s], directions[f"{prefix}{link}"])
        for link in ("Thigh", "Tibia"):
            world[f"{prefix}{link}"] = _apply(torso.lower_frame[s], directions[f"{prefix}{link}"])
    return _place_points(world, shape, torso, foot_yaw_rad), torso


def pose_robot_points(robot, joint_angles_rad: np.ndarray, shape: BodyShape | str = "average",
                      *, root_position_m: Any = None, root_rotation: Any = None,
                      camera: CameraPlacement | None = None) -> np.ndarray:
    """Kinect points of an ideal demonstrator posed by a robot's own joint angles.

    The demonstrator's virtual joints sit on the robot's joint axes: each limb segment points,
    in its torso-segment frame of the mapping (the upper torso's per-side frames for the arms,
    the lower torso's for the legs, the head frame for the head), where the robot's link points
    in its mother link's frame, by Pinocchio's forward kinematics of the robot's URDF
    (:func:`robot_segment_directions`), with the demonstrator's own segment lengths; the upper
    torso turns on the lower one as the robot's waist does. The inverse of the mapping on that
    robot (``galvvj_angles(..., robot=robot)``) for every angle it decides, computed without it.

    Args:
        robot: a loaded robot.
        joint_angles_rad: ``(n, n_joints)`` or ``(n_joints,)`` the robot's joint angles.
        shape, root_position_m, root_rotation, camera: as :func:`pose_points`.

    Returns:
        ``(n, 25, 3)`` Kinect camera-space metres, SDK joint order.
    """
    shape = BODY_SHAPES[shape] if isinstance(shape, str) else shape
    camera = CameraPlacement() if camera is None else camera
    angles = np.atleast_2d(np.asarray(joint_angles_rad, dtype=float))
    n = len(angles)
    if root_position_m is None:
        root_position_m = (0.0, 0.0, standing_root_height_m(shape))
    root = _per_frame(root_position_m, n, (3,))
    rotation = _per_frame(np.eye(3) if root_rotation is None else root_rotation, n, (3, 3))
    world, _ = _robot_world(robot, angles, shape, root, rotation, None)
    return camera.world_to_camera(world)


def _robot_program(robot, points_m: np.ndarray, time_s: np.ndarray,
                   nao_angles: Mapping[str, np.ndarray]) -> np.ndarray:
    """The robot's joint angles for a program posed with NAO's angles: the angles its own
    GA-LVVJ finds on the noise-free NAO-posed skeleton (so that the motion is the program's on
    every robot, feet planted), clipped into its limits; the head's yaw is the program's.
    ``(n, n_joints)``; the joints of no truth role keep the initial posture."""
    from .mapping import galvvj_angles
    from .robot_description import ROLE_INDEX

    found = galvvj_angles(points_m, time_s=time_s, robot=robot)
    out = np.tile(robot.initial_joint_angles(), (len(points_m), 1))
    signs = dict(zip(("HeadYaw", "HeadPitch"), robot.structure.head_signs, strict=True))
    for role in truth_roles(robot):
        k = robot.joint_index[robot.roles[role]]
        value = (nao_angles["HeadYaw"] if role == "HeadYaw"
                 else found.angles_rad[:, ROLE_INDEX[role]])
        out[:, k] = np.clip(signs.get(role, 1.0) * value, robot.lower_rad[k], robot.upper_rad[k])
    return out


def leg_angles_for_ankle(ankle_from_hip_m: np.ndarray, thigh_m: float, tibia_m: float
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """HipRoll, HipPitch, KneePitch (rad) that put the ankle at ``ankle_from_hip_m``.

    ``ankle_from_hip_m (n, 3)`` is the ankle relative to the hip in the lower-torso frame of that
    side. NAO's leg with HipYawPitch = 0 has three joints for the three coordinates, so the
    solution is unique with the knee bent forward (KneePitch >= 0). Returns also ``(n,)`` bool
    "reachable" (the distance is at most the leg length).
    """
    a = np.asarray(ankle_from_hip_m, dtype=np.float64)
    distance = np.linalg.norm(a, axis=1)
    cos_knee = (distance**2 - thigh_m**2 - tibia_m**2) / (2.0 * thigh_m * tibia_m)
    reachable = (cos_knee <= 1.0 + 1e-12) & (cos_knee >= -1.0)
    knee = np.arccos(np.clip(cos_knee, -1.0, 1.0))
    hip_roll = np.arctan2(a[:, 1], -a[:, 2])
    # In the hip-roll frame the leg lies in its x-z plane; R_y(hp) turns the bent-leg vector
    # v = (-tibia sin kp, 0, -thigh - tibia cos kp) onto the ankle direction w.
    w_x, w_z = a[:, 0], -np.hypot(a[:, 1], a[:, 2])
    v_x, v_z = -tibia_m * np.sin(knee), -thigh_m - tibia_m * np.cos(knee)
    hip_pitch = np.arctan2(w_x, w_z) - np.arctan2(v_x, v_z)
    hip_pitch = (hip_pitch + np.pi) % (2.0 * np.pi) - np.pi
    return hip_roll, hip_pitch, knee, reachable


# ---------------------------------------------------------------------------------------------
# Motion programs.

def _smooth_keys(t: np.ndarray, keys: Sequence[tuple[float, float]]) -> np.ndarray:
    """Smoothstep interpolation through ``(time, value)`` keys, held beyond the ends."""
    times = np.array([k[0] for k in keys], dtype=np.float64)
    values = np.array([k[1] for k in keys], dtype=np.float64)
    if len(times) == 1:
        return np.full_like(t, values[0])
    i = np.clip(np.searchsorted(times, t, side="right") - 1, 0, len(times) - 2)
    span = times[i + 1] - times[i]
    u = np.clip((t - times[i]) / np.where(span > 0, span, 1.0), 0.0, 1.0)
    return values[i] + u * u * (3.0 - 2.0 * u) * (values[i + 1] - values[i])


def _ramp(t: np.ndarray, start: float, end: float) -> np.ndarray:
    """0 before ``start``, 1 after ``end``, smoothstep between."""
    return _smooth_keys(t, ((start, 0.0), (end, 1.0)))


RELAXED_ARMS_RAD: dict[str, float] = {
    "LShoulderPitch": 1.40, "LShoulderRoll": 0.18, "LElbowYaw": -1.20, "LElbowRoll": -0.45,
    "RShoulderPitch": 1.40, "RShoulderRoll": -0.18, "RElbowYaw": 1.20, "RElbowRoll": 0.45,
}


@dataclass
class _Motion:
    """Per-frame description of a program before the legs are solved."""

    t: np.ndarray
    angles: dict[str, np.ndarray]  # arm and head angles; leg angles of free (swing) legs
    root_xy: np.ndarray  # (n, 2) SpineBase over the floor
    yaw: np.ndarray  # (n,) heading of the lower torso
    lean: np.ndarray  # (n, 2) forward lean, side lean of the lower torso
    twist: np.ndarray  # (n, 3) upper torso relative to the lower one
    ankle_target: dict[float, np.ndarray]  # side -> (n, 3) world ankle where the leg is solved
    solved: dict[float, np.ndarray]  # side -> (n,) weight of the solved leg (1) vs free angles (0)
    supports: dict[float, np.ndarray]  # side -> (n,) weight of the leg in the root height (0..1)
    foot_yaw: np.ndarray  # (n, 2)
    hand_state: np.ndarray  # (n, 2)
    events: dict[str, Any]


def _frames_of(t: np.ndarray, seconds: float) -> int:
    return int(np.searchsorted(t, seconds - 1e-9))


def _base_motion(t: np.ndarray, shape: BodyShape) -> _Motion:
    n = len(t)
    angles = {name: np.full(n, value) for name, value in RELAXED_ARMS_RAD.items()}
    angles["HeadYaw"] = np.zeros(n)
    angles["HeadPitch"] = np.zeros(n)
    standing = {s: np.tile((shape.hip_forward_m, s * shape.hip_half_width_m,
                            shape.ankle_height_m), (n, 1)) for s in (1.0, -1.0)}
    hand_state = np.full((n, 2), HandState.OPEN, dtype=np.int8)
    hand_state[t < 0.2] = HandState.UNKNOWN
    return _Motion(
        t=t, angles=angles, root_xy=np.zeros((n, 2)), yaw=np.zeros(n), lean=np.zeros((n, 2)),
        twist=np.zeros((n, 3)), ankle_target=standing,
        solved={s: np.ones(n) for s in (1.0, -1.0)},
        supports={s: np.ones(n) for s in (1.0, -1.0)},
        foot_yaw=np.zeros((n, 2)), hand_state=hand_state, events={})


def _breathing(m: _Motion, scale: float) -> None:
    """Small idle motion of torso and head, so that no frame is exactly static."""
    t = m.t / scale
    m.twist[:, 0] += 0.06 * np.sin(2 * np.pi * t / 3.1)
    m.twist[:, 1] += 0.04 + 0.02 * np.sin(2 * np.pi * t / 2.3)
    m.twist[:, 2] += 0.02 * np.sin(2 * np.pi * t / 3.7 + 1.0)
    m.lean[:, 0] += 0.02 * np.sin(2 * np.pi * t / 4.3)
    m.angles["HeadYaw"] += 0.15 * np.sin(2 * np.pi * t / 5.0)
    m.angles["HeadPitch"] += 0.08 * np.sin(2 * np.pi * t / 3.3 + 0.5)
    for name in ("LShoulderPitch", "RShoulderPitch"):
        m.angles[name] += 0.05 * np.sin(2 * np.pi * t / 2.9 + (0.0 if name[0] == "L" else 1.3))


def _experiment1(t: np.ndarray, shape: BodyShape, scale: float) -> _Motion:
    """Paper Section 7.1: right-arm motion in double support, left foot lift, single support."""
    m = _base_motion(t, shape)

    def keys(*pairs: tuple[float, float]) -> np.ndarray:
        return _smooth_keys(t, [(time * scale, value) for time, value in pairs])

    # Double support, about 85 motion loops of one frame: the right arm moves.
    times = (0.0, 0.4, 1.0, 1.5, 2.0, 2.5, 2.8)
    right_arm = {
        "RShoulderPitch": (1.40, 1.40, 0.40, -0.70, 0.20, 1.00, 1.30),
        "RShoulderRoll": (-0.18, -0.18, -0.50, -0.25, -1.00, -0.60, -0.30),
        "RElbowYaw": (1.20, 1.20, 0.60, 0.20, 0.90, 1.40, 1.20),
        "RElbowRoll": (0.45, 0.45, 1.20, 0.60, 1.30, 0.80, 0.50),
    }
    # Single support postures on the right leg (left leg free): knee up, leg to the side,
    # leg back with the knee bent, an arabesque with the torso leaning forward.
    pose_times = (2.8, 3.3, 4.0, 4.6, 5.3, 5.9, 6.6, 7.2, 8.0, 8.6, 9.2)
    postures = {
        "LHipRoll": (0.10, 0.10, 0.10, 0.55, 0.55, 0.12, 0.12, 0.15, 0.15, 0.10, 0.10),
        "LHipPitch": (-0.90, -0.90, -0.90, -0.15, -0.15, 0.35, 0.35, 0.40, 0.40, -0.90, -0.90),
        "LKneePitch": (1.30, 1.30, 1.30, 0.35, 0.35, 1.30, 1.30, 0.25, 0.25, 1.30, 1.30),
        "LShoulderPitch": (1.40, 0.80, 0.80, 0.30, 0.30, 0.20, 0.20, -0.30, -0.30, 0.80, 0.80),
        "LShoulderRoll": (0.18, 0.50, 0.50, 1.10, 1.10, 0.10, 0.10, 0.30, 0.30, 0.50, 0.50),
        "LElbowYaw": (-1.20, -0.80, -0.80, -0.50, -0.50, -1.00, -1.00, -0.40, -0.40, -0.80,
                      -0.80),
        "LElbowRoll": (-0.45, -0.60, -0.60, -0.30, -0.30, -0.50, -0.50, -0.20, -0.20, -0.60,
                       -0.60),
        "RShoulderPitch": (1.30, 0.80, 0.80, 0.30, 0.30, 0.20, 0.20, 0.40, 0.40, 0.80, 0.80),
        "RShoulderRoll": (-0.30, -0.50, -0.50, -1.10, -1.10, -0.10, -0.10, -0.80, -0.80, -0.50,
                          -0.50),
        "RElbowYaw": (1.20, 0.80, 0.80, 0.50, 0.50, 1.00, 1.00, 0.60, 0.60, 0.80, 0.80),
        "RElbowRoll": (0.50, 0.60, 0.60, 0.30, 0.30, 0.50, 0.50, 0.40, 0.40, 0.60, 0.60),
    }
    lean_forward = (0.0, 0.05, 0.05, 0.0, 0.0, 0.15, 0.15, 0.40, 0.40, 0.05, 0.05)
    double = t < 2.8 * scale
    for name, values in postures.items():
        track = keys(*zip(pose_times, values, strict=True))
        if name in right_arm:
            track = np.where(double, keys(*zip(times, right_arm[name], strict=True)), track)
        elif name in m.angles:
            track = np.where(double, m.angles[name], track)
        m.angles[name] = track
    m.lean[:, 0] += keys(*zip(pose_times, lean_forward, strict=True))

    # Weight over the right foot before the lift, then the left leg is freed: its angles blend
    # from the solved standing leg to the posture track over the mode-switch phase.
    shift = keys((2.2, 0.0), (2.8, 1.0))
    m.root_xy[:, 1] = -0.9 * shape.hip_half_width_m * shift
    m.solved[1.0] = 1.0 - keys((2.8, 0.0), (3.3, 1.0))
    m.supports[1.0] = m.solved[1.0]
    closed = (t > 1.4 * scale) & (t < 2.2 * scale) | (t > 6.0 * scale) & (t < 7.0 * scale)
    m.hand_state[closed, 1] = HandState.CLOSED
    phases = [("double", 0.0, 2.8), ("switch", 2.8, 3.3), ("single", 3.3, 9.2)]
    m.events["phases"] = [{"name": name, "start_frame": _frames_of(t, a * scale),
                           "end_frame": _frames_of(t, b * scale) if b < 9.2 else len(t)}
                          for name, a, b in phases]
    _breathing(m, scale)
    return m


def _walk(t: np.ndarray, shape: BodyShape, scale: float) -> _Motion:
    """Stand, two side-step cycles 0.3 m to the left, stand, a 45 deg turn left, stand."""
    m = _base_motion(t, shape)
    n = len(t)
    # Low stepping (4 cm): walking lifts the feet "to some low height by turns" (paper 4.2),
    # below the 5 cm single-support threshold.
    step_s, pause_s, lift_m = 0.5 * scale, 0.1 * scale, 0.04
    side_step_m, turn_step_rad = 0.15, math.pi / 8
    standing_local = {s: np.array([shape.hip_forward_m, s * shape.hip_half_width_m])
                      for s in (1.0, -1.0)}
    # Piecewise: a list of steps (foot, start, end, root/foot targets), replayed on the frames.
    steps = []
    clock = 1.0 * scale
    root_xy, yaw = np.zeros(2), 0.0
    ankle_xy = {s: standing_local[s].copy() for s in (1.0, -1.0)}
    foot_yaw = {1.0: 0.0, -1.0: 0.0}
    phases = [("stand", 0.0, clock)]
    for kind in ("side_step", "turn"):
        start = clock
        for _cycle in range(2):
            for s in (1.0, -1.0):
                if kind == "side_step":
                    new_root, new_yaw = root_xy + (0.0, side_step_m / 2), yaw
                    new_ankle = ankle_xy[s] + (0.0, side_step_m)
                    new_foot_yaw = foot_yaw[s]
                else:
                    new_root, new_yaw = root_xy, yaw + turn_step_rad / 2
                    target_yaw = foot_yaw[s] + turn_step_rad
                    c, si = math.cos(target_yaw), math.sin(target_yaw)
                    new_ankle = root_xy + np.array([[c, -si], [si, c]]) @ standing_local[s]
                    new_foot_yaw = target_yaw
                steps.append((s, clock, clock + step_s, root_xy.copy(), new_root, yaw, new_yaw,
                              ankle_xy[s].copy(), new_ankle, foot_yaw[s], new_foot_yaw))
                root_xy, yaw, ankle_xy[s], foot_yaw[s] = new_root, new_yaw, new_ankle, new_foot_yaw
                clock += step_s + pause_s
        phases.append((kind, start, clock))
        # The last stand is long enough for the robot's slower gait to finish the turn.
        stand_s = (1.0 if kind == "side_step" else 3.0) * scale
        phases.append(("stand", clock, clock + stand_s))
        clock += stand_s
    duration = clock

    # Replay: every quantity holds its last value and moves only during its step.
    m.root_xy[:] = 0.0
    ankle = {s: np.tile(np.append(standing_local[s], shape.ankle_height_m), (n, 1))
             for s in (1.0, -1.0)}
    for (s, a, b, r0, r1, y0, y1, f0, f1, fy0, fy1) in steps:
        u = _ramp(t, a, b)
        after = t >= a
        m.root_xy[after] = (r0 + np.outer(u, r1 - r0))[after]
        m.yaw[after] = (y0 + u * (y1 - y0))[after]
        ankle[s][after, :2] = (f0 + np.outer(u, f1 - f0))[after]
        swing = (t > a) & (t < b)
        ankle[s][:, 2] += np.where(swing, lift_m * np.sin(np.pi * np.clip((t - a) / (b - a),
                                                                          0.0, 1.0)), 0.0)
        k = 0 if s > 0 else 1
        m.foot_yaw[after, k] = (fy0 + u * (fy1 - fy0))[after]
    m.ankle_target = ankle
    # The upper body leads the turn a little and the arms swing with the steps.
    m.twist[:, 0] += 0.12 * np.sin(np.pi * _ramp(t, phases[3][1], phases[3][2]))
    swing = 0.12 * np.sin(2 * np.pi * t / (2 * (step_s + pause_s)))
    m.angles["LShoulderPitch"] += swing
    m.angles["RShoulderPitch"] -= swing
    m.angles["HeadYaw"] += 0.25 * np.sin(np.pi * _ramp(t, phases[3][1], phases[3][2]))
    m.hand_state[t >= 0.2] = HandState.CLOSED
    _breathing(m, scale)

    m.events["phases"] = [{"name": name, "start_frame": _frames_of(t, a),
                           "end_frame": _frames_of(t, b) if b < duration else n}
                          for name, a, b in phases]
    m.events["steps"] = [{"foot": "left" if s > 0 else "right", "lift_frame": _frames_of(t, a),
                          "land_frame": _frames_of(t, b)} for (s, a, b, *_rest) in steps]
    m.events["displacement_m"] = [float(root_xy[0]), float(root_xy[1])]
    m.events["turn_rad"] = float(yaw)
    m.events["side_step_m"] = 2 * side_step_m
    return m


def _wave(t: np.ndarray, shape: BodyShape, scale: float, waves: int = 4) -> _Motion:
    """A hello wave with the right arm: raise, oscillate the elbow ``waves`` times, lower."""
    m = _base_motion(t, shape)
    period = 0.6 * scale
    raise_a, raise_b = 0.8 * scale, 1.6 * scale
    wave_b = raise_b + waves * period
    lower_b = wave_b + 0.8 * scale
    up = _ramp(t, raise_a, raise_b) - _ramp(t, wave_b, lower_b)
    waving = (t >= raise_b) & (t < wave_b)
    phase = 2 * np.pi * (t - raise_b) / period
    oscillation = np.where(waving, np.sin(phase), 0.0)
    posture = {"RShoulderPitch": -0.50, "RShoulderRoll": -1.00, "RElbowYaw": 1.40,
               "RElbowRoll": 1.10}
    for name, value in posture.items():
        m.angles[name] = m.angles[name] + up * (value - RELAXED_ARMS_RAD[name])
    m.angles["RElbowRoll"] += 0.30 * oscillation
    m.angles["RElbowYaw"] += 0.25 * oscillation
    m.angles["HeadPitch"] -= 0.10 * up  # looking up a little at the waving hand
    m.hand_state[t >= 0.2, 1] = np.where(up[t >= 0.2] > 0.5, HandState.OPEN, HandState.CLOSED)
    bounds = [0, *(_frames_of(t, x) for x in (raise_a, raise_b, wave_b, lower_b)), len(t)]
    m.events["phases"] = [{"name": name, "start_frame": a, "end_frame": b} for name, a, b in zip(
        ("stand", "raise", "wave", "lower", "stand"), bounds[:-1], bounds[1:], strict=True)]
    _breathing(m, scale)
    m.events["wave_count"] = waves
    m.events["wave_period_s"] = period
    return m


_DURATION_S = {"experiment1": 9.2, "walk": 9.8, "wave": 0.8 + 0.8 + 4 * 0.6 + 0.8 + 0.6}
_BUILDERS = {"experiment1": _experiment1, "walk": _walk, "wave": _wave}


def _solve_motion(m: _Motion, shape: BodyShape, reach: float
                  ) -> tuple[dict[str, np.ndarray], _Torso]:
    """Root height from the supporting legs, then every solved leg by analytic IK."""
    n = len(m.t)
    rotation = _rot_z(m.yaw) @ _rot_y(m.lean[:, 0]) @ _rot_x(m.lean[:, 1])
    # Each leg asks for the root height that puts its ankle target at ``reach`` of its length:
    # for a hip at root + o, |target - hip| = r gives z = target_z - o_z + sqrt(r^2 - h^2). The
    # root takes the lowest request among the legs that support it; a leg leaving the support
    # fades out (its request rises by up to 1 m), so the height stays continuous.
    r = reach * shape.leg_m
    requests = []
    for s in (1.0, -1.0):
        offset = _apply(rotation, (shape.hip_forward_m, s * shape.hip_half_width_m,
                                   -shape.hip_drop_m))
        horizontal = m.ankle_target[s][:, :2] - m.root_xy - offset[:, :2]
        z = m.ankle_target[s][:, 2] - offset[:, 2] + np.sqrt(
            np.maximum(r**2 - np.sum(horizontal**2, axis=1), 0.0))
        requests.append(z + (1.0 - m.supports[s]))
    root = np.column_stack((m.root_xy, np.minimum(*requests)))
    torso = _torso(shape, root, rotation, m.twist)
    angles = dict(m.angles)
    for s, prefix in ((1.0, "L"), (-1.0, "R")):
        local = np.einsum("nji,nj->ni", torso.lower_frame[s], m.ankle_target[s] - torso.hip[s])
        hr, hp, kp, ok = leg_angles_for_ankle(local, shape.thigh_m, shape.tibia_m)
        weight = m.solved[s]
        if not np.all(ok | (weight < 1.0)):
            raise RuntimeError(f"synthetic program: {prefix} ankle target out of reach at frame "
                               f"{int(np.flatnonzero(~ok & (weight >= 1.0))[0])}")
        for name, solved in (("HipRoll", hr), ("HipPitch", hp), ("KneePitch", kp)):
            free = angles.get(f"{prefix}{name}", np.zeros(n))
            angles[f"{prefix}{name}"] = weight * solved + (1.0 - weight) * free
    return angles, torso


@dataclass(frozen=True)
class JointNoise:
    """Kinect-like error of one group of joints, per coordinate (calibrated on real Kinect v2
    recordings: ``docs/noise.md``, ``benchmarks/calibrate_noise.py``).

    Attributes:
        slow_m: standard deviation of the slowly varying error (an Ornstein-Uhlenbeck process
            per coordinate: Kinect's skeleton is smoothed, so most of its error is slow).
        slow_tau_s: its correlation time.
        jitter_m: standard deviation of the frame-to-frame (white) jitter on top.
        leap_probability: probability per point and frame that a leaping error starts (the
            point jumps 10-30 cm for 1-2 frames).
    """

    slow_m: float
    slow_tau_s: float
    jitter_m: float
    leap_probability: float


#: Per joint group, the medians over the four real recordings of datasets/real measured by
#: ``benchmarks/calibrate_noise.py`` (docs/noise.md). A leap moves a point away and back, two
#: measured moves of over 10 cm, so the starting probability is half the measured share of
#: such moves (for the hands, whose real fast motion makes some of them, a quarter).
JOINT_NOISE: dict[str, JointNoise] = {
    "torso": JointNoise(0.0046, 0.43, 0.0002, 0.0),
    "head": JointNoise(0.0037, 0.31, 0.0001, 0.0),
    "arm": JointNoise(0.0083, 0.34, 0.0004, 0.0013),
    "hand": JointNoise(0.0108, 0.26, 0.0034, 0.0048),
    "leg": JointNoise(0.0127, 0.46, 0.0007, 0.0020),
    "foot": JointNoise(0.0030, 0.17, 0.0007, 0.0061),
}
#: Kinect joints of each noise group.
NOISE_GROUPS: dict[str, tuple[str, ...]] = {
    "torso": ("SpineBase", "SpineMid", "SpineShoulder", "Neck", "ShoulderLeft", "ShoulderRight",
              "HipLeft", "HipRight"),
    "head": ("Head",),
    "arm": ("ElbowLeft", "ElbowRight", "WristLeft", "WristRight"),
    "hand": ("HandLeft", "HandRight", "HandTipLeft", "HandTipRight", "ThumbLeft", "ThumbRight"),
    "leg": ("KneeLeft", "KneeRight", "AnkleLeft", "AnkleRight"),
    "foot": ("FootLeft", "FootRight"),
}
#: Inferred points: their slow error is this many times their group's.
INFERRED_ERROR_FACTOR = 3.0
LEAP_RANGE_M = (0.10, 0.30)


def _noise(points: np.ndarray, rng: np.random.Generator, fps: float
           ) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """Kinect-like errors on camera-space points: returns points, joint states and counts.

    Per joint group (:data:`JOINT_NOISE`): a slow error (Ornstein-Uhlenbeck, per coordinate),
    white jitter and leaping errors; on the distal joints, runs of inferred frames (with a
    larger slow error) and of lost frames (NaN).
    """
    n = points.shape[0]
    state = np.full((n, N_JOINTS), TrackingState.TRACKED, dtype=np.int8)
    slow_m = np.zeros(N_JOINTS)
    decay = np.zeros(N_JOINTS)
    jitter_m = np.zeros(N_JOINTS)
    leap_p = np.zeros(N_JOINTS)
    for group, names in NOISE_GROUPS.items():
        spec = JOINT_NOISE[group]
        for name in names:
            j = JOINT_INDEX[name]
            slow_m[j], jitter_m[j], leap_p[j] = spec.slow_m, spec.jitter_m, spec.leap_probability
            decay[j] = math.exp(-1.0 / (fps * spec.slow_tau_s))
    # x_k = a x_(k-1) + sqrt(1 - a^2) sigma e_k: stationary, standard deviation sigma.
    innovations = rng.normal(size=(n, N_JOINTS, 3))
    slow = np.empty((n, N_JOINTS, 3))
    slow[0] = innovations[0] * slow_m[:, None]
    drive = (np.sqrt(1.0 - decay ** 2) * slow_m)[:, None]
    for k in range(1, n):
        slow[k] = decay[:, None] * slow[k - 1] + drive * innovations[k]
    noisy = points + slow + rng.normal(size=points.shape) * jitter_m[None, :, None]

    distal = [JOINT_INDEX[f"{limb}{side}"] for side in ("Left", "Right")
              for limb in ("Wrist", "Hand", "HandTip", "Thumb", "Ankle", "Foot", "Elbow", "Knee")]

    def runs(rate_per_s: float, length: tuple[int, int]) -> list[tuple[int, int, int]]:
        out = []
        for joint in distal:
            for _ in range(rng.poisson(rate_per_s * n / fps)):
                start = int(rng.integers(0, max(n - 1, 1)))
                out.append((joint, start, min(n, start + int(rng.integers(*length)))))
        return out

    for joint, a, b in runs(0.08, (3, 13)):
        state[a:b, joint] = TrackingState.INFERRED
    inferred = state == TrackingState.INFERRED
    extra = (INFERRED_ERROR_FACTOR - 1.0) * slow
    noisy[inferred] += extra[inferred]
    starts = (rng.random((n, N_JOINTS)) < leap_p[None, :]) & ~inferred
    leap = starts.copy()
    longer = np.flatnonzero(rng.random(int(starts.sum())) < 0.5)   # half the leaps last 2 frames
    rows, cols = np.nonzero(starts)
    second = rows[longer] + 1
    keep = second < n
    leap[second[keep], cols[longer][keep]] = True
    leap &= ~inferred
    direction = rng.normal(size=(len(rows), 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    offsets = np.zeros((n, N_JOINTS, 3))
    offsets[rows, cols] = direction * rng.uniform(*LEAP_RANGE_M, (len(rows), 1))
    offsets[second[keep], cols[longer][keep]] = offsets[rows[longer][keep], cols[longer][keep]]
    noisy[leap] += offsets[leap]
    for joint, a, b in runs(0.02, (1, 6)):
        state[a:b, joint] = TrackingState.NOT_TRACKED
    lost = state == TrackingState.NOT_TRACKED
    noisy[lost] = np.nan
    counts = {"model": {group: dataclasses.asdict(spec) for group, spec in JOINT_NOISE.items()},
              "inferred_error_factor": INFERRED_ERROR_FACTOR,
              "leap_range_m": list(LEAP_RANGE_M),
              "leaps": int((starts & ~lost).sum()),
              "leap_frames": int((leap & ~lost).sum()),
              "inferred_points": int((inferred & ~lost).sum()),
              "lost_points": int(lost.sum())}
    return noisy, state, counts


def _noisy_hands(hand_state: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Hand states drop out to Unknown / NotTracked / Lasso in short runs."""
    out = hand_state.copy()
    n = len(out)
    for column in range(2):
        for _ in range(rng.poisson(n / 60)):
            start = int(rng.integers(0, max(n - 1, 1)))
            value = rng.choice([HandState.UNKNOWN, HandState.NOT_TRACKED, HandState.LASSO])
            out[start:start + int(rng.integers(1, 6)), column] = value
    return out


def _stable_seed(seed: int, *names: str) -> list[int]:
    return [int(seed)] + [zlib.crc32(name.encode()) for name in names]


def synthesize(program: str, shape: BodyShape | str = "average", *, seed: int = 0,
               noise: bool = True, fps: float = 30.0, duration_scale: float = 1.0,
               camera: CameraPlacement | None = None, robot: Any = None) -> SynthResult:
    """A synthetic demonstrator session with ground truth and known events.

    Args:
        program: one of :data:`PROGRAMS`.
        shape: a :class:`BodyShape` or a name in :data:`BODY_SHAPES`.
        seed: seeds the noise (the motion itself is deterministic).
        noise: add Kinect-like noise (jitter, leaps, inferred and lost points, face-angle noise,
            hand-state dropouts); the truth is the same either way.
        fps: frame rate of the session.
        duration_scale: stretches the program in time (times the shape's ``tempo``).
        camera: Kinect placement (default :class:`CameraPlacement`, level, 2.5 m, 0.8 m high).
        robot: a loaded robot other than NAO: the demonstrator is posed by that robot's own
            joint angles (:func:`pose_robot_points`; the program's NAO-posed motion mapped onto
            it, clipped into its limits) and the truth names that robot's joints
            (:func:`truth_roles`). Default: NAO's angles, posed analytically.
    """
    if program not in PROGRAMS:
        raise ImitateEvalError(f"unknown synthetic program {program!r} "
                               f"(known: {', '.join(PROGRAMS)})")
    if isinstance(shape, str):
        if shape not in BODY_SHAPES:
            raise ImitateEvalError(f"unknown body shape {shape!r} "
                                   f"(known: {', '.join(BODY_SHAPES)})")
        shape = BODY_SHAPES[shape]
    if not (fps > 0 and duration_scale > 0):
        raise ImitateEvalError(f"fps ({fps}) and duration_scale ({duration_scale}) must be > 0")
    camera = CameraPlacement() if camera is None else camera
    scale = duration_scale * shape.tempo
    n = max(2, int(round(_DURATION_S[program] * scale * fps)))
    t = np.arange(n) / fps
    motion = _BUILDERS[program](t, shape, scale)
    angles, torso = _solve_motion(motion, shape, reach=0.993)
    world = _pose_world(angles, shape, torso, motion.foot_yaw)
    points = camera.world_to_camera(world)
    truth = {name: angles[name].copy() for name in POSE_JOINTS}
    face = np.column_stack((-angles["HeadPitch"], angles["HeadYaw"], np.zeros(n)))
    if robot is not None:
        # Posed again by the robot's own angles (the program's motion on that robot).
        joint_angles = _robot_program(robot, points, t, angles)
        world, _ = _robot_world(robot, joint_angles, shape, torso.spine_base, torso.lower,
                                motion.foot_yaw)
        points = camera.world_to_camera(world)
        truth = {robot.roles[r]: joint_angles[:, robot.joint_index[robot.roles[r]]].copy()
                 for r in truth_roles(robot)}
        signs = dict(zip(("HeadYaw", "HeadPitch"), robot.structure.head_signs, strict=True))
        for k, role in ((0, "HeadPitch"), (1, "HeadYaw")):
            if role in robot.roles:
                value = signs[role] * truth[robot.roles[role]]
                face[:, k] = -value if role == "HeadPitch" else value

    events = {"program": program, "shape": shape.name, "fps": fps, "n_frames": n,
              "duration_scale": duration_scale, "camera": dataclasses.asdict(camera)}
    events.update(motion.events)
    if robot is not None:
        events["robot"] = robot.name
    if program == "experiment1":
        lift = world[:, JOINT_INDEX["AnkleLeft"], 2] - world[0, JOINT_INDEX["AnkleLeft"], 2]
        above = np.flatnonzero(lift > 0.05)
        events["left_foot_lift_frame"] = int(np.flatnonzero(lift > 1e-7)[0])  # off the floor
        events["left_foot_above_h0_frame"] = int(above[0]) if above.size else None
        events["max_left_foot_lift_m"] = float(lift.max())

    hand_state = motion.hand_state
    joint_state = None
    if noise:
        rng = np.random.default_rng(_stable_seed(seed, program, shape.name))
        points, joint_state, counts = _noise(points, rng, fps)
        face = face + rng.normal(0.0, 0.02, face.shape)
        hand_state = _noisy_hands(hand_state, rng)
        events["noise"] = counts | {"face_angle_rad": 0.02}
    else:
        events["noise"] = None
    session = make_session(points, source=f"{program}_{shape.name}.synthetic",
                           time_s=t, joint_state=joint_state, hand_state=hand_state,
                           face_angles_rad=face, truth_rad=truth)
    return SynthResult(session=session, events=events)


# ---------------------------------------------------------------------------------------------
# Writing sessions (used by ``imitate-eval synth``).

SESSION_FORMATS: tuple[str, ...] = ("parquet", "csv", "csv.gz")


def write_synthetic(result: SynthResult, out_dir: str | Path, fmt: str = "parquet") -> Path:
    """Write ``<program>_<shape>.<fmt>`` (``<program>_<shape>_<robot>.<fmt>`` for a session posed
    for another robot than NAO) into ``out_dir`` (atomically); return its path."""
    from .ingest import write_session

    if fmt not in SESSION_FORMATS:
        raise ImitateEvalError(f"--format: unknown session format {fmt!r} (known: "
                               f"{', '.join(SESSION_FORMATS)})")
    robot = result.events.get("robot")
    stem = f"{result.events['program']}_{result.events['shape']}"
    path = Path(out_dir) / (f"{stem}.{fmt}" if robot is None else f"{stem}_{robot}.{fmt}")
    return write_session(result.session, path)
