"""GA-LVVJ joint mapping, head and hand mapping (Zhang et al. 2018, Sections 3.2-3.4).

The human skeleton model gets virtual joints that sit on NAO's joint axes, and each joint angle
is read from a link vector expressed in the frame of its mother link. Every frame here is
(x forward, y left, z up), the axes of NAO's torso frame, so NAO's own joint formulas hold on
both sides of the body; a side is described once by :class:`Side` (its points and its sign
``s``: +1 left, -1 right) and every formula below is written once for both sides.

Frames (rotation matrices, columns = axes in camera coordinates):

* upper torso of side s (eqs. 2-3): ``z = unit(V_1-2)``, ``x = unit(s (V_2-S x V_1-2))``,
  ``y = z x x``; lower torso (eqs. 15-16): ``z = unit(V_0-1)``, ``x = unit(s (V_0-H x V_0-1))``.
* upper arm ``R_UT R_y(ShoulderPitch) R_z(ShoulderRoll)``;
  thigh ``R_LT R_x(HipRoll) R_y(HipPitch)``.

Angles (NAO's chains: upper arm ``R_y(p) R_z(r) e_x``, forearm ``R_x(ey) R_z(er) e_x``, thigh
``R_x(hr) R_y(hp) (-e_z)``, tibia ``R_y(kp) (-e_z)`` in the thigh frame):

* ShoulderPitch ``atan2(-u_z, u_x)``, ShoulderRoll ``asin(u_y)`` (eqs. 4-7 by their stated
  meaning; eq. 4 as printed has the cross-product operands swapped and returns pi - |pitch|).
* ElbowRoll ``-s acos(f_x)`` (eq. 14 gives the magnitude; NAO's LElbowRoll <= 0, RElbowRoll >= 0),
  ElbowYaw ``atan2(f_z / sin er, f_y / sin er)`` (eqs. 10-13).
* HipRoll ``atan2(d_y, -d_z)``, HipPitch ``-asin(d_x)`` (eqs. 17-20 as printed).
* KneePitch ``atan2(-t . x_th, t . d)``: eq. 23 with a sign, measured about the hip-pitch axis,
  which stays defined when the leg is straight (the printed normal N_17-18-19 vanishes there).

Where a vector that decides an angle degenerates (a straight elbow for ElbowYaw, an upper arm along
the shoulder-pitch axis for ShoulderPitch, a missing point), the angle keeps its last well-defined
value (before the first one: the paper's initial posture, ShoulderPitch = pi/2, all else 0) and is
flagged. Holding is a forward fill over frames, vectorised; there is no loop over frames.
See docs/mapping.md for the derivation and the choices the paper leaves open.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from . import mapping_kernels as kernels
from .config import Config, MappingConfig
from .errors import RobotModelError
from .skeleton import JOINT_INDEX, HandState

if TYPE_CHECKING:   # robot.py imports this module
    from .robot import Robot
    from .session import Session

#: Per-side joints in the order of :data:`CANONICAL_JOINTS` (NAO names without the L/R prefix).
SIDE_JOINTS: tuple[str, ...] = (
    "ShoulderPitch", "ShoulderRoll", "ElbowYaw", "ElbowRoll", "WristYaw", "Hand",
    "HipYawPitch", "HipRoll", "HipPitch", "KneePitch", "AnklePitch", "AnkleRoll",
)
#: Every angle the mapping produces, NAO names: left side, right side, then the head. NAO's
#: RHipYawPitch is not one of them: it mimics LHipYawPitch (one motor, facts sheet §1.1).
CANONICAL_JOINTS: tuple[str, ...] = (
    tuple(f"L{j}" for j in SIDE_JOINTS)
    + tuple(f"R{j}" for j in SIDE_JOINTS if j != "HipYawPitch")
    + ("HeadYaw", "HeadPitch")
)
CANONICAL_INDEX: dict[str, int] = {name: i for i, name in enumerate(CANONICAL_JOINTS)}

#: The joints GA-LVVJ itself decides from link vectors (Section 3.2), per side.
GALVVJ_SIDE_JOINTS: tuple[str, ...] = (
    "ShoulderPitch", "ShoulderRoll", "ElbowYaw", "ElbowRoll", "HipRoll", "HipPitch", "KneePitch",
)
GALVVJ_JOINTS: tuple[str, ...] = (
    tuple(f"L{j}" for j in GALVVJ_SIDE_JOINTS) + tuple(f"R{j}" for j in GALVVJ_SIDE_JOINTS)
)
#: Head angles (Section 3.3): from face tracking when the session has it.
HEAD_JOINTS: tuple[str, ...] = ("HeadYaw", "HeadPitch")
#: Hand opening fractions (Section 3.4), NAO's LHand/RHand: 0 closed ... 1 open.
HAND_JOINTS: tuple[str, ...] = ("LHand", "RHand")

#: The paper's initial posture (Section 3.2): ShoulderPitch = pi/2, every other angle 0.
INITIAL_POSTURE_RAD: dict[str, float] = {
    name: (np.pi / 2 if name.endswith("ShoulderPitch") else 0.0) for name in CANONICAL_JOINTS
}

#: Torso models: the paper's four segments, one frame for all limbs (ref. 28), a fixed frame
#: (refs. 13/27). The compare command maps the same sessions with each.
TORSO_VARIANTS: tuple[str, ...] = ("segmented", "single", "world")

_TRIVIAL_UNIT = 1e-12  # a link shorter than this (m) is treated as missing


@dataclass(frozen=True)
class Side:
    """One side of the body: its NAO prefix, its Kinect suffix and its mirror sign ``s``."""

    prefix: str  # "L" or "R": NAO joint names
    kinect: str  # "Left" or "Right": Kinect joint names
    sign: float  # s = +1 left, -1 right

    def point(self, limb: str) -> str:
        return f"{limb}{self.kinect}"

    def joint(self, name: str) -> str:
        return f"{self.prefix}{name}"


SIDES: tuple[Side, Side] = (Side("L", "Left", 1.0), Side("R", "Right", -1.0))

_SPINE = ("SpineBase", "SpineMid", "SpineShoulder", "Neck", "Head")


def _frame_points(torso: str, part: str, side: Side | None = None) -> tuple[str, ...]:
    """Kinect points a torso frame is built from (``part``: upper, lower or head)."""
    if torso == "world":  # fixed once for the whole session
        return ()
    if torso == "single":
        return ("SpineBase", "SpineShoulder", "ShoulderLeft", "ShoulderRight")
    if part == "head":
        return ("SpineMid", "SpineShoulder", "ShoulderLeft", "ShoulderRight")
    if part == "upper":
        return ("SpineMid", "SpineShoulder", side.point("Shoulder"))
    return ("SpineBase", "SpineMid", side.point("Hip"))


def _joint_points(torso: str) -> dict[str, tuple[str, ...]]:
    """Kinect points each canonical angle depends on, for one torso variant."""
    table: dict[str, tuple[str, ...]] = {}
    for side in SIDES:
        shoulder = _frame_points(torso, "upper", side) + (side.point("Shoulder"),
                                                          side.point("Elbow"))
        elbow = shoulder + (side.point("Wrist"),)
        hip = _frame_points(torso, "lower", side) + (side.point("Hip"), side.point("Knee"))
        knee = hip + (side.point("Ankle"),)
        per_joint = {
            "ShoulderPitch": shoulder, "ShoulderRoll": shoulder, "ElbowYaw": elbow,
            "ElbowRoll": elbow, "WristYaw": (), "Hand": (), "HipYawPitch": (), "HipRoll": hip,
            "HipPitch": hip, "KneePitch": knee, "AnklePitch": knee, "AnkleRoll": hip,
        }
        for joint, points in per_joint.items():
            if side.joint(joint) in CANONICAL_INDEX:
                table[side.joint(joint)] = tuple(dict.fromkeys(points))
    table["HeadYaw"] = ()
    table["HeadPitch"] = _frame_points(torso, "head") + ("Neck", "Head")
    return table


#: Points each angle needs, per torso variant: ``variant -> joint -> Kinect point names``.
JOINT_POINTS: dict[str, dict[str, tuple[str, ...]]] = {
    torso: _joint_points(torso) for torso in TORSO_VARIANTS}


def _torso_links(torso: str, part: str, side: Side | None = None) -> tuple[tuple[str, str], ...]:
    """The link vectors (from, to) a torso frame is built from (see :func:`_frame_points`)."""
    if torso == "world":
        return ()
    if torso == "single":
        return (("SpineBase", "SpineShoulder"), ("ShoulderRight", "ShoulderLeft"))
    if part == "head":
        return (("SpineMid", "SpineShoulder"), ("ShoulderRight", "ShoulderLeft"))
    if part == "upper":
        return (("SpineMid", "SpineShoulder"), ("SpineShoulder", side.point("Shoulder")))
    return (("SpineBase", "SpineMid"), ("SpineBase", side.point("Hip")))


def _joint_links(torso: str) -> dict[str, tuple[tuple[str, str], ...]]:
    """The link vectors that decide each canonical angle, for one torso variant: a target may
    jump further than ``max_jump_rad`` only in a frame where one of them turned fast."""
    table: dict[str, tuple[tuple[str, str], ...]] = {}
    for side in SIDES:
        upper_arm = (side.point("Shoulder"), side.point("Elbow"))
        forearm = (side.point("Elbow"), side.point("Wrist"))
        thigh = (side.point("Hip"), side.point("Knee"))
        tibia = (side.point("Knee"), side.point("Ankle"))
        shoulder = _torso_links(torso, "upper", side) + (upper_arm,)
        hip = _torso_links(torso, "lower", side) + (thigh,)
        per_joint = {
            "ShoulderPitch": shoulder, "ShoulderRoll": shoulder, "ElbowYaw": shoulder + (forearm,),
            "ElbowRoll": shoulder + (forearm,), "HipRoll": hip, "HipPitch": hip,
            "KneePitch": hip + (tibia,), "AnklePitch": hip + (tibia,), "AnkleRoll": hip,
        }
        for joint, links in per_joint.items():
            table[side.joint(joint)] = links
    table["HeadPitch"] = _torso_links(torso, "head") + (("Neck", "Head"),)
    return table


#: Link vectors deciding each angle, per torso variant (joints without any: none).
JOINT_LINKS: dict[str, dict[str, tuple[tuple[str, str], ...]]] = {
    torso: _joint_links(torso) for torso in TORSO_VARIANTS}


@dataclass(frozen=True)
class AngleSet:
    """The output of :func:`galvvj_angles` for ``n`` frames.

    Attributes:
        joint_names: :data:`CANONICAL_JOINTS`.
        angles_rad: ``(n, k)`` human skeleton model angles in NAO's conventions, radians; never
            NaN (held values where undefined). LHand/RHand are 0 here (points carry no hand
            state: :func:`map_session` fills them) and HeadYaw is 0 (not observable from one
            Neck->Head vector).
        degenerate: ``(n, k)`` bool, the value is held from the last well-defined frame (a
            degenerate vector or a missing point decided it).
        weight: ``(n, k)`` how much of the measured change each angle took (1: the measurement,
            0: held, in between: ill-conditioned, see :mod:`imitate_eval.continuity`).
        frames: rotation matrices ``(n, 3, 3)``, columns = frame axes
            x, y, z in camera coordinates, NaN where undefined: ``left_upper``,
            ``right_upper``, ``left_lower``, ``right_lower`` (torso segments), ``head`` (the
            mean upper-torso frame the head pitch is read in), ``left_upper_arm``,
            ``right_upper_arm``, ``left_thigh``, ``right_thigh`` (built from the held angles, so
            defined wherever their torso frame is).
    """

    joint_names: tuple[str, ...]
    angles_rad: np.ndarray
    degenerate: np.ndarray
    frames: Mapping[str, np.ndarray]
    weight: np.ndarray | None = None

    @property
    def ill_conditioned(self) -> np.ndarray:
        """``(n, k)`` bool: the angle moved only part of the way to its measurement."""
        if self.weight is None:
            return np.zeros_like(self.degenerate)
        return (self.weight > 0.0) & (self.weight < 1.0)

    def angle(self, name: str) -> np.ndarray:
        """``(n,)`` radians of one canonical joint (or role)."""
        return self.angles_rad[:, self.joint_names.index(name)]


@dataclass(frozen=True)
class MappingResult:
    """Joint targets for one session.

    Attributes:
        joint_names: robot joint names driven (through ``robot.canonical``), canonical order.
        human_rad: ``(n, k)`` the human skeleton model's angles in the robot's convention
            (``sign * angle + offset``), before clamping.
        target_rad: ``(n, k)`` the same, clamped to the robot's limits (end of Section 3.2).
        degenerate: ``(n, k)`` bool, value held from the last well-defined frame (degenerate
            geometry, a missing or held point, an untracked face, a hand state that is neither
            open nor closed).
        inferred: ``(n, k)`` bool, a Kinect-inferred point decided the value.
        valid: ``(n,)`` bool, every point the GA-LVVJ and head angles need was present and
            nothing of those was held (hand-state holds, the paper's rule, do not count).
        mapping_us_per_frame: wall time of the mapping, microseconds per frame.
        ill_conditioned: ``(n, k)`` bool or None, the angle was near its singular direction and
            moved only part of the way to its measurement (:mod:`imitate_eval.continuity`).
        jump_limited: ``(n, k)`` bool or None, the target was held to ``max_jump_rad`` from the
            previous one (no deciding link turned fast enough to explain a larger jump).
    """

    joint_names: tuple[str, ...]
    human_rad: np.ndarray
    target_rad: np.ndarray
    degenerate: np.ndarray
    inferred: np.ndarray
    valid: np.ndarray
    mapping_us_per_frame: float
    ill_conditioned: np.ndarray | None = None
    jump_limited: np.ndarray | None = None


def _hold(values: np.ndarray, ok: np.ndarray, initial: float) -> tuple[np.ndarray, np.ndarray]:
    """Forward-fill ``values (n,)`` where ``ok`` is False, ``initial`` before the first ok one.

    Returns the filled values and the "held" flags (``~ok``).
    """
    held = ~ok
    if not held.any():
        return values, held
    good = np.flatnonzero(ok)
    out = np.array(values, dtype=np.float64, copy=True)
    if good.size == 0:
        out[:] = initial
        return out, held
    bad = np.flatnonzero(held)
    last = np.searchsorted(good, bad) - 1  # index into good of the last good frame before
    out[bad] = np.where(last >= 0, values[good[np.maximum(last, 0)]], initial)
    return out, held


def _hold_columns(values: np.ndarray, ok: np.ndarray, initial: float
                  ) -> tuple[np.ndarray, np.ndarray]:
    filled = [_hold(values[:, j], ok[:, j], initial) for j in range(values.shape[1])]
    return (np.stack([f[0] for f in filled], axis=1).reshape(values.shape),
            np.stack([f[1] for f in filled], axis=1).reshape(values.shape))


@dataclass(frozen=True)
class AngleRules:
    """The per-frame rules of :func:`galvvj_angles` (``[mapping]`` of the configuration).

    ``degenerate_sin``: at or below this sine from its singular direction an angle is undefined
    (held); ``ill_sin`` / ``well_sin``: between them it is blended towards its measurement
    (:func:`~imitate_eval.continuity.conditioning_weight`); ``max_hyperextension_rad``: a knee
    bent more than this is flexed forwards whatever the projection's sign; ``torso_template``:
    the torso frames are built from the two rigid bodies of the torso fitted to their averaged
    shapes (:mod:`imitate_eval.mapping_kernels`), with ``template_tau_s`` and ``outlier_m``,
    for the segmented torso (the one-frame variants use the measured points); ``bend_shrinkage``:
    each body's bend relative to the whole torso is shrunk towards its running mean as far as
    the fits' noise explains its variation (docs/mapping.md, "The torso template").
    """

    degenerate_sin: float = 1e-3
    ill_sin: float = 0.05
    well_sin: float = 0.2
    max_hyperextension_rad: float = 0.2
    torso_template: bool = True
    template_tau_s: float = 3.0
    outlier_m: float = 0.06
    bend_shrinkage: bool = True
    limb_fit: bool = True
    limb_tau_s: float = 10.0
    limb_outlier_m: float = 0.1
    limb_anchor: bool = True
    #: Knee and ankle on the plane through the hip holding the lower torso's forward axis: only
    #: for legs without a twist joint (NAO's, HipYawPitch held), :func:`_leg_plane_params`.
    leg_plane: bool = True
    #: With the limb fit: each arm bone's direction in its upper-torso frame shrunk towards its
    #: running mean over ``arm_shrink_tau_s`` as far as the bone lengths' noise explains its
    #: variation (``mapping_kernels._arm_shrinkage``).
    arm_shrinkage: bool = True
    arm_shrink_tau_s: float = 1.0
    arm_shrink_max_sd: float = 1.0

    @classmethod
    def from_config(cls, mapping: MappingConfig) -> AngleRules:
        blend = mapping.temporal_filter != "none"
        return cls(degenerate_sin=mapping.degenerate_sin,
                   ill_sin=mapping.ill_conditioned_sin if blend else 0.0,
                   well_sin=mapping.well_conditioned_sin if blend else 0.0,
                   max_hyperextension_rad=mapping.max_hyperextension_rad,
                   torso_template=mapping.temporal_filter == "torso-template",
                   template_tau_s=mapping.torso_template_tau_s,
                   outlier_m=mapping.torso_outlier_m,
                   bend_shrinkage=mapping.torso_bend_shrinkage,
                   limb_fit=mapping.limb_fit and mapping.temporal_filter == "torso-template",
                   limb_tau_s=mapping.limb_length_tau_s, limb_outlier_m=mapping.limb_outlier_m,
                   arm_shrinkage=mapping.arm_shrinkage,
                   arm_shrink_tau_s=mapping.arm_shrinkage_tau_s,
                   arm_shrink_max_sd=mapping.arm_shrinkage_max_sd)

    def params(self) -> np.ndarray:
        """The kernel's parameter array (``mapping_kernels.P_*``)."""
        return np.array([self.degenerate_sin, self.ill_sin, self.well_sin,
                         self.max_hyperextension_rad, 1.0 if self.torso_template else 0.0,
                         self.template_tau_s, self.outlier_m,
                         1.0 if self.bend_shrinkage else 0.0,
                         1.0 if self.limb_fit and self.torso_template else 0.0,
                         self.limb_tau_s, self.limb_outlier_m,
                         1.0 if self.limb_anchor else 0.0,
                         1.0 if self.leg_plane else 0.0,
                         1.0 if self.arm_shrinkage else 0.0, self.arm_shrink_tau_s,
                         self.arm_shrink_max_sd])


#: The plain per-frame formulas (``[mapping] temporal_filter = "none"``): no blending, no torso
#: template.
PER_FRAME_RULES = AngleRules(ill_sin=0.0, well_sin=0.0, torso_template=False, limb_fit=False)

_VARIANT_CODE = {"segmented": kernels.SEGMENTED, "single": kernels.SINGLE,
                 "world": kernels.WORLD}
_FRAME_KEYS = ("left_upper", "right_upper", "left_lower", "right_lower", "head",
               "left_upper_arm", "right_upper_arm", "left_thigh", "right_thigh")


def _initial_angles() -> np.ndarray:
    return np.array([INITIAL_POSTURE_RAD[name] for name in CANONICAL_JOINTS])


def _leg_plane_params(params: np.ndarray, spec: np.ndarray | None) -> np.ndarray:
    """``params`` with the leg plane off for a robot whose legs have a twist joint (the
    plane holds thigh and tibia only while the hip's yaw is held, as NAO's is): its limb
    methods are in ``spec`` (``limb_kernels``), None for NAO's own formulas."""
    if spec is None:
        return params
    from . import limb_kernels

    legs = spec[[limb_kernels.BLOCK_LEFT_LEG, limb_kernels.BLOCK_RIGHT_LEG], limb_kernels.L_METHOD]
    if np.all((legs == limb_kernels.SWING) | (legs == limb_kernels.ABSENT)):
        return params
    params = params.copy()
    params[kernels.P_LEG_PLANE] = 0.0
    return params


def galvvj_angles(points_m: np.ndarray, *, degenerate_sin: float | None = None,
                  torso: str = "segmented", usable: np.ndarray | None = None,
                  rules: AngleRules | None = None,
                  time_s: np.ndarray | None = None, robot: Any = None) -> AngleSet:
    """GA-LVVJ angles of every frame (the geometric core of the mapping).

    Args:
        points_m: ``(n, 25, 3)`` Kinect camera-space metres, SDK joint order; NaN marks a point
            that must not be used (untracked, or inferred under the "hold" policy).
        degenerate_sin: overrides ``rules.degenerate_sin``: a cross product shorter than this
            fraction of the product of the link lengths is degenerate, and the angle it decides
            is held.
        torso: ``segmented`` (the paper's four torso segments), ``single`` (one frame from
            SpineBase->SpineShoulder and the shoulder line) or ``world`` (a fixed frame facing
            the demonstrator's forward in the first frame where it is defined, camera +y up).
        usable: optional ``(n, 25)`` bool; points where it is False are treated as missing.
        rules: the conditioning and torso rules (default :class:`AngleRules`);
            :data:`PER_FRAME_RULES` gives the paper's per-frame formulas.
        time_s: ``(n,)`` frame times (default 30 frames per second), for the torso template.
        robot: a robot with a structure (``limbs.RobotStructure``): the angles on its own axes,
            one per role (``robot_description.ROLES``), its link frames; default NAO's
            canonical angles below.

    Returns:
        :class:`AngleSet` over :data:`CANONICAL_JOINTS`: shoulders, elbows, hips, knees from the
        points; WristYaw = 0 and HipYawPitch = 0 (not decided by GA-LVVJ; the paper fixes the
        wrists); AnklePitch = -(HipPitch + KneePitch) and AnkleRoll = -HipRoll, which keep each
        foot parallel to its lower-torso frame; HeadPitch from the Neck->Head vector in the head
        frame, HeadYaw = 0; LHand = RHand = 0. Each angle is continued from the frame before
        (:mod:`imitate_eval.continuity`, scan 1): exactly the measured value where it is well
        conditioned, blended towards it where it is ill-conditioned, held where undefined.
        Computed frame by frame by :func:`imitate_eval.mapping_kernels.galvvj_step`, the same
        step :class:`FrameMapper` takes.
    """
    if torso not in TORSO_VARIANTS:
        raise ValueError(f"unknown torso model {torso!r} (known: {', '.join(TORSO_VARIANTS)})")
    rules = AngleRules() if rules is None else rules
    if degenerate_sin is not None:
        rules = dataclasses.replace(rules, degenerate_sin=float(degenerate_sin))
    points_m = np.asarray(points_m, dtype=np.float64)
    if points_m.ndim != 3 or points_m.shape[1:] != (len(JOINT_INDEX), 3):
        raise ValueError(f"points_m has shape {points_m.shape}, expected (n, 25, 3)")
    n = points_m.shape[0]
    if usable is not None:
        points_m = np.where(np.asarray(usable, dtype=bool)[..., None], points_m, np.nan)
    times = (np.arange(n) / 30.0 if time_s is None
             else np.ascontiguousarray(time_s, dtype=np.float64))
    structure = getattr(robot, "structure", None)
    names = CANONICAL_JOINTS
    if structure is not None:
        from . import limb_kernels
        from .robot_description import ROLES

        names = ROLES
        angles, weights = np.empty((n, len(names))), np.empty((n, len(names)))
        frames = np.empty((n, kernels.N_FRAMES, 3, 3))
        limb_kernels.robot_batch(
            np.ascontiguousarray(points_m), times, _VARIANT_CODE[torso],
            _leg_plane_params(rules.params(), structure.spec),
            np.ascontiguousarray(structure.spec),
            limb_kernels.robot_initial_state(structure.initial_roles,
                                             structure.initial_bend_axes),
            angles, weights, frames)
        return AngleSet(joint_names=names, angles_rad=angles, degenerate=weights == 0,
                        frames={key: frames[:, k] for k, key in enumerate(_FRAME_KEYS)},
                        weight=weights)
    angles = np.empty((n, kernels.N_CANONICAL))
    weights = np.empty((n, kernels.N_CANONICAL))
    frames = np.empty((n, kernels.N_FRAMES, 3, 3))
    kernels.galvvj_batch(np.ascontiguousarray(points_m), times, _VARIANT_CODE[torso],
                         rules.params(), kernels.initial_state(_initial_angles()), angles,
                         weights, frames)
    return AngleSet(joint_names=names, angles_rad=angles, degenerate=weights == 0,
                    frames={key: frames[:, k] for k, key in enumerate(_FRAME_KEYS)},
                    weight=weights)


def torso_frames(points_m: np.ndarray, *, torso: str = "segmented",
                 degenerate_sin: float = 1e-3) -> dict[str, np.ndarray]:
    """The torso-segment frames of every frame (the plain per-frame formulas).

    Args:
        points_m: ``(n, 25, 3)`` Kinect camera-space metres (NaN where missing).
        torso: one of :data:`TORSO_VARIANTS` (for ``single`` and ``world`` the four are equal).
        degenerate_sin: a frame whose defining cross product is shorter than this fraction of
            the product of its two vectors' lengths is undefined.

    Returns:
        ``left_upper``, ``right_upper``, ``left_lower``, ``right_lower``, ``head``:
        ``(n, 3, 3)`` rotations, columns = axes x (forward), y (left), z (up) in camera
        coordinates; NaN where undefined.
    """
    frames = galvvj_angles(points_m, torso=torso, rules=dataclasses.replace(
        PER_FRAME_RULES, degenerate_sin=degenerate_sin)).frames
    return {key: frames[key] for key in _FRAME_KEYS[:5]}


def hand_openings(hand_state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """NAO LHand/RHand opening fractions from Kinect hand states (Section 3.4).

    Args:
        hand_state: ``(n, 2)`` :class:`~imitate_eval.skeleton.HandState`, columns left, right.

    Returns:
        ``(n, 2)`` float opening (Open -> 1.0, Closed -> 0.0, any other state keeps the last
        open/closed value, 0.0 (closed) before the first one) and ``(n, 2)`` bool "held".
    """
    hand_state = np.asarray(hand_state)
    is_open = hand_state == HandState.OPEN
    decided = is_open | (hand_state == HandState.CLOSED)
    return _hold_columns(is_open.astype(np.float64), decided, 0.0)


def face_head_angles(face_angles_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """NAO HeadYaw, HeadPitch from face-tracking angles (Section 3.3).

    ``face_angles_rad`` is ``(n, 3)`` pitch, yaw, roll in the convention of
    :class:`~imitate_eval.session.Session` (yaw > 0 to the demonstrator's left = NAO HeadYaw > 0;
    pitch > 0 lifts the chin = NAO HeadPitch < 0). Returns ``(n, 2)`` (HeadYaw, HeadPitch) and
    ``(n, 2)`` bool "held" (a NaN face angle keeps the last value, 0 before the first).
    """
    face = np.asarray(face_angles_rad, dtype=np.float64)
    head = np.stack((face[:, 1], -face[:, 0]), axis=1)
    return _hold_columns(head, np.isfinite(head), 0.0)


def _robot_columns(robot: Robot) -> list[tuple[int, str, float, float, float, float]]:
    """``(canonical column, robot joint, sign, offset, lower, upper)`` for each driven joint."""
    canonical: Mapping[str, tuple[str, float, float]] = robot.canonical
    robot_names = list(robot.joint_names)
    lower = np.asarray(robot.lower_rad, dtype=np.float64)
    upper = np.asarray(robot.upper_rad, dtype=np.float64)
    columns = []
    for name in CANONICAL_JOINTS:
        if name not in canonical:
            continue
        robot_joint, sign, offset = canonical[name]
        if robot_joint not in robot_names:
            raise RobotModelError(f"canonical joint {name} maps to {robot_joint!r}, which is not "
                                  f"a joint of the robot model")
        j = robot_names.index(robot_joint)
        columns.append((CANONICAL_INDEX[name], robot_joint, float(sign), float(offset),
                        float(lower[j]), float(upper[j])))
    return columns


@dataclass(frozen=True)
class _RobotSide:
    """What :func:`mapping_kernels.targets_step` needs of a robot, a configuration and a torso
    variant, as arrays (built once per mapping)."""

    joint_names: tuple[str, ...]
    canon: np.ndarray
    sign: np.ndarray
    offset: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    kind: np.ndarray
    periodic: np.ndarray
    link_a: np.ndarray
    link_b: np.ndarray
    joint_links: np.ndarray
    max_jump: float
    turn_rad: float
    initial_targets: np.ndarray
    #: The angle slots the step writes: NAO's canonical joints, or (on a robot with a
    #: structure, ``limbs.RobotStructure``) every role, decided on the robot's own axes.
    slot_names: tuple[str, ...] = CANONICAL_JOINTS
    points_table: Mapping[str, tuple[str, ...]] | None = None
    decided: tuple[str, ...] = GALVVJ_JOINTS
    spec: np.ndarray | None = None
    initial_state: np.ndarray | None = None

    @classmethod
    def build(cls, robot: Any, config: Config, torso: str) -> _RobotSide:
        if getattr(robot, "structure", None) is not None:
            return cls._on_robot_axes(robot, config, torso)
        columns = _robot_columns(robot)
        names = [CANONICAL_JOINTS[c[0]] for c in columns]
        continuity = config.mapping.temporal_filter != "none"   # "none": per-frame formulas
        kind = np.array([kernels.KIND_HAND if name in HAND_JOINTS else
                         kernels.KIND_HEAD if name in HEAD_JOINTS else kernels.KIND_ANGLE
                         for name in names], dtype=np.int8)
        links = sorted({link for table in JOINT_LINKS[torso].values() for link in table})
        index = {link: i for i, link in enumerate(links)}
        width = max([len(v) for v in JOINT_LINKS[torso].values()] + [1])
        joint_links = np.full((len(CANONICAL_JOINTS), width), -1, dtype=np.int64)
        for joint, joint_table in JOINT_LINKS[torso].items():
            for k, link in enumerate(joint_table):
                joint_links[CANONICAL_INDEX[joint], k] = index[link]
        sign = np.array([c[2] for c in columns])
        offset = np.array([c[3] for c in columns])
        return cls(
            joint_names=tuple(c[1] for c in columns),
            canon=np.array([c[0] for c in columns], dtype=np.int64), sign=sign, offset=offset,
            lower=np.array([c[4] for c in columns]), upper=np.array([c[5] for c in columns]),
            kind=kind, periodic=np.array([continuity and name not in HAND_JOINTS
                                          for name in names]),
            link_a=np.array([JOINT_INDEX[a] for a, _ in links], dtype=np.int64),
            link_b=np.array([JOINT_INDEX[b] for _, b in links], dtype=np.int64),
            joint_links=joint_links,
            max_jump=config.mapping.max_jump_rad if continuity else np.inf,
            turn_rad=config.mapping.jump_turn_rad,
            initial_targets=np.array([INITIAL_POSTURE_RAD[name] for name in names]) * sign
            + offset)

    @classmethod
    def _on_robot_axes(cls, robot: Any, config: Config, torso: str) -> _RobotSide:
        """The generic GA-LVVJ of :mod:`imitate_eval.limb_kernels`: a column per role the robot
        has, in role order, already in the robot's own angles (NAO's convention for the head,
        which face tracking gives; the column's sign turns it into the robot's)."""
        from . import limb_kernels
        from .limbs import decided_roles, role_links, role_points
        from .robot_description import ROLE_INDEX, ROLES

        structure = robot.structure
        roles = [role for role in ROLES if role in robot.roles]
        head_sign = dict(zip(HEAD_JOINTS, structure.head_signs, strict=True))
        index = {j: k for k, j in enumerate(robot.joint_names)}
        joints = [robot.roles[role] for role in roles]
        continuity = config.mapping.temporal_filter != "none"
        links_table = role_links(structure, set(roles), torso)
        links = sorted({link for table in links_table.values() for link in table})
        link_index = {link: i for i, link in enumerate(links)}
        width = max([len(v) for v in links_table.values()] + [1])
        joint_links = np.full((len(ROLES), width), -1, dtype=np.int64)
        for role, role_table in links_table.items():
            for k, link in enumerate(role_table):
                joint_links[ROLE_INDEX[role], k] = link_index[link]
        canon = np.array([ROLE_INDEX[role] for role in roles], dtype=np.int64)
        sign = np.array([head_sign.get(role, 1.0) for role in roles])
        lower = np.asarray(robot.lower_rad, dtype=np.float64)
        upper = np.asarray(robot.upper_rad, dtype=np.float64)
        head = [role for role in HEAD_JOINTS if role in robot.roles]
        return cls(
            joint_names=tuple(joints), canon=canon, sign=sign, offset=np.zeros(len(roles)),
            lower=np.array([lower[index[j]] for j in joints]),
            upper=np.array([upper[index[j]] for j in joints]),
            kind=np.array([kernels.KIND_HAND if role in HAND_JOINTS else
                           kernels.KIND_HEAD if role in HEAD_JOINTS else kernels.KIND_ANGLE
                           for role in roles], dtype=np.int8),
            periodic=np.array([continuity and role not in HAND_JOINTS for role in roles]),
            link_a=np.array([JOINT_INDEX[a] for a, _ in links], dtype=np.int64),
            link_b=np.array([JOINT_INDEX[b] for _, b in links], dtype=np.int64),
            joint_links=joint_links,
            max_jump=config.mapping.max_jump_rad if continuity else np.inf,
            turn_rad=config.mapping.jump_turn_rad,
            initial_targets=structure.initial_roles[canon] * sign,
            slot_names=ROLES, points_table=role_points(structure, set(roles), torso),
            decided=tuple(r for r in decided_roles(structure) if r in robot.roles)
            + tuple(head),
            spec=np.ascontiguousarray(structure.spec),
            initial_state=limb_kernels.robot_initial_state(structure.initial_roles,
                                                           structure.initial_bend_axes))

    @property
    def on_robot_axes(self) -> bool:
        return self.spec is not None

    def angle_state(self) -> np.ndarray:
        """The step's fresh state (previous angles: the initial posture)."""
        if self.on_robot_axes:
            return self.initial_state.copy()
        return kernels.initial_state(_initial_angles())

    def target_state(self) -> np.ndarray:
        return kernels.initial_target_state(len(self.link_a), self.initial_targets)

    def args(self) -> tuple:
        return (self.canon, self.sign, self.offset, self.lower, self.upper, self.kind,
                self.periodic, self.link_a, self.link_b, self.joint_links, self.max_jump,
                self.turn_rad)


def _usable(tracked: np.ndarray, inferred: np.ndarray, config: Config) -> np.ndarray:
    """Points the mapping uses: tracked (and, under the "hold" policy, not only inferred)."""
    if config.mapping.inferred_policy == "hold":
        return tracked & ~inferred
    return tracked


def map_session(session: Session, robot: Robot, config: Config | None = None, *,
                torso: str = "segmented") -> MappingResult:
    """Map every frame of a session to robot joint targets (Sections 3.2-3.4).

    Untracked points (and inferred ones under ``config.mapping.inferred_policy == "hold"``) are
    not used: the angles they decide keep their last value. Head angles come from the session's
    face angles when it has them, otherwise HeadPitch from the Neck->Head vector (HeadYaw 0).
    Hands follow the hand states. Angles are converted through ``robot.canonical``
    (``robot_joint = sign * angle + offset``), continued (scan 2 of
    :mod:`imitate_eval.continuity`) and clamped to the robot's limits. Frame by frame, by the
    step :class:`FrameMapper` takes (:func:`mapping_kernels.map_batch`).

    Args:
        session: the session.
        robot: the robot (its ``joint_names``, ``lower_rad``, ``upper_rad`` and ``canonical:
            canonical NAO name -> (robot joint, sign, offset)`` are read).
        config: thresholds (default :class:`~imitate_eval.config.Config`).
        torso: one of :data:`TORSO_VARIANTS`.
    """
    if torso not in TORSO_VARIANTS:
        raise ValueError(f"unknown torso model {torso!r} (known: {', '.join(TORSO_VARIANTS)})")
    config = Config() if config is None else config
    started = time.perf_counter()
    side = _RobotSide.build(robot, config, torso)
    usable = _usable(session.tracked, session.inferred, config)
    n = session.n_frames
    points = np.ascontiguousarray(np.where(usable[..., None], session.points_m, np.nan))
    use_face = session.face_angles_rad is not None
    face = (np.ascontiguousarray(session.face_angles_rad, dtype=np.float64) if use_face
            else np.full((n, 3), np.nan))
    k = len(side.slot_names)
    slot = {name: i for i, name in enumerate(side.slot_names)}
    angles, weights = np.empty((n, k)), np.empty((n, k))
    frames = np.empty((n, kernels.N_FRAMES, 3, 3))
    columns = len(side.joint_names)
    human, target = np.empty((n, columns)), np.empty((n, columns))
    limited = np.empty((n, columns), dtype=bool)
    held = np.zeros((n, k), dtype=bool)    # the step holds hands and head; the rest stay False
    times = np.ascontiguousarray(session.time_s, dtype=np.float64)
    params = _leg_plane_params(AngleRules.from_config(config.mapping).params(), side.spec)
    hands = np.ascontiguousarray(session.hand_state, dtype=np.int8)
    if side.on_robot_axes:
        from . import limb_kernels

        limb_kernels.robot_map_batch(points, times, _VARIANT_CODE[torso], params, side.spec,
                                     side.angle_state(), face, hands, use_face, *side.args(),
                                     side.target_state(), angles, weights, frames, human,
                                     target, limited, held)
    else:
        kernels.map_batch(points, times, _VARIANT_CODE[torso], params, side.angle_state(),
                          face, hands, use_face, *side.args(), side.target_state(), angles,
                          weights, frames, human, target, limited, held)
    elapsed = time.perf_counter() - started

    held |= weights == 0
    ill = (weights > 0) & (weights < 1)
    table = JOINT_POINTS[torso] if side.points_table is None else side.points_table
    needed = {name: list(points_) for name, points_ in table.items()}
    if use_face:
        for name in HEAD_JOINTS:
            needed[name] = []
    missing = np.zeros((n, k), dtype=bool)
    inferred = np.zeros((n, k), dtype=bool)
    used_inferred = session.inferred & usable
    for name, points_ in needed.items():
        if points_:
            idx = [JOINT_INDEX[point] for point in points_]
            missing[:, slot[name]] = ~usable[:, idx].all(axis=1)
            inferred[:, slot[name]] = used_inferred[:, idx].any(axis=1)
    decided = [slot[j] for j in side.decided if j not in HEAD_JOINTS]
    decided += ([slot[j] for j in HEAD_JOINTS if j in side.decided or not side.on_robot_axes]
                if use_face else [slot["HeadPitch"]]
                if "HeadPitch" in side.decided or not side.on_robot_axes else [])
    valid = ~(missing[:, decided] | held[:, decided]).any(axis=1)
    canon = side.canon
    return MappingResult(
        joint_names=side.joint_names,
        human_rad=human,
        target_rad=target,
        degenerate=held[:, canon] | missing[:, canon],
        inferred=inferred[:, canon],
        valid=valid,
        mapping_us_per_frame=1e6 * elapsed / n if n else 0.0,
        ill_conditioned=ill[:, canon],
        jump_limited=limited,
    )


class FrameMapper:
    """The mapping one frame at a time (live teleoperation, the paper's use): a stateful mapper
    that carries what the continuity rules and the torso template need from frame to frame.

    It takes the very steps :func:`map_session` takes for each frame
    (:func:`mapping_kernels.galvvj_step` and :func:`~mapping_kernels.targets_step`), so a
    session fed frame by frame gives the same targets, bit for bit. ``map_frame`` returns the
    targets of :attr:`joint_names` (radians, in the robot's convention and limits; the hands'
    opening fractions). One call is one compiled call on buffers made once: nothing is built
    per frame but, without ``out=``, the returned array.

    Example::

        mapper = FrameMapper(load_robot("nao"))
        targets = np.empty(len(mapper.joint_names))
        for points, t in kinect_stream:            # (25, 3) float64 camera metres, seconds
            mapper.map_frame(points, t, out=targets)
    """

    def __init__(self, robot: Any, config: Config | None = None, *,
                 torso: str = "segmented") -> None:
        if torso not in TORSO_VARIANTS:
            raise ValueError(f"unknown torso model {torso!r} "
                             f"(known: {', '.join(TORSO_VARIANTS)})")
        config = Config() if config is None else config
        self._side = _RobotSide.build(robot, config, torso)
        self._variant = _VARIANT_CODE[torso]
        self._params = _leg_plane_params(AngleRules.from_config(config.mapping).params(),
                                         self._side.spec)
        self._hold_inferred = config.mapping.inferred_policy == "hold"
        self._n = len(self._side.joint_names)
        self._step, self._fresh_floats, self._ints = self._context()
        self._floats = self._fresh_floats.copy()

    @property
    def joint_names(self) -> tuple[str, ...]:
        return self._side.joint_names

    def reset(self) -> None:
        """Forget every earlier frame (a new demonstrator, a new session)."""
        self._floats[:] = self._fresh_floats

    def _context(self) -> tuple[Any, np.ndarray, np.ndarray]:
        """The compiled step and its context buffers (floats with the state of no frame yet)."""
        side = self._side
        if side.on_robot_axes:
            from . import limb_kernels

            return (limb_kernels.robot_frame_step, *limb_kernels.pack_robot_context(
                self._variant, self._params, side.spec, side.angle_state(), *side.args(),
                side.target_state(), self._hold_inferred))
        return (kernels.frame_step, *kernels.pack_frame_context(
            self._variant, self._params, side.angle_state(), *side.args(),
            side.target_state(), self._hold_inferred))

    def map_frame(self, points_m: np.ndarray, time_s: float, *,
                  joint_state: np.ndarray | None = None,
                  hand_state: np.ndarray | None = None,
                  face_angles_rad: np.ndarray | None = None,
                  out: np.ndarray | None = None) -> np.ndarray:
        """The targets of one frame.

        Args:
            points_m: ``(25, 3)`` float64 Kinect camera-space metres, SDK order; NaN where
                missing.
            time_s: the frame's time (s), increasing from call to call.
            joint_state: ``(25,)`` integer Kinect tracking states (default: every finite point
                tracked); untracked points (and inferred ones under the "hold" policy) are
                not used.
            hand_state: ``(2,)`` integer Kinect hand states (left, right); default unknown
                (the hands keep their last opening).
            face_angles_rad: ``(3,)`` face-tracking (pitch, yaw, roll) for the head; default:
                HeadPitch from the Neck->Head vector.
            out: a float64 array of ``len(joint_names)`` to write the targets into (the
                fastest call); default a new array.

        Returns:
            ``out`` (or the new array): the targets in :attr:`joint_names` order.
        """
        if out is None:
            out = np.empty(self._n)
        if not self._step(points_m, time_s, joint_state, hand_state, face_angles_rad,
                          self._floats, self._ints, out):
            raise ValueError(f"map_frame: points_m must be (25, 3), joint_state (25,) and out "
                             f"({self._n},); got {np.shape(points_m)}, "
                             f"{None if joint_state is None else np.shape(joint_state)}, "
                             f"{np.shape(out)}")
        return out
