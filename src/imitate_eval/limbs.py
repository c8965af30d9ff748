"""The mapping's view of a robot: its limbs' chains, axes and link directions, from the URDF.

A description (:mod:`imitate_eval.robot_description`) says which joint plays each role; this
module reads the rest from the model at the zero posture and turns it into the constants of
:mod:`imitate_eval.limb_kernels` (:class:`RobotStructure`):

* the **body frame** (x forward, y left, z up), in which every axis and direction is expressed:
  z the URDF root's z axis, y the line from the right shoulder to the left one, x = y x z;
* per limb, its joints **in chain order** (the URDF's parent-child order, whatever the role
  names), each joint's **axis** (Pinocchio's Jacobian column at the zero posture), the **link
  directions**: a link with a twist joint (NAO's ElbowYaw, iCub's shoulder_yaw, NAO's WristYaw
  for the forearm) points along that joint's axis, the axis it turns about; a link without one
  from its first joint's centre to the next (NAO's thigh, hip to knee). With NAO's axes this
  reproduces NAO's own convention (upper arm along x, 15 mm beside the elbow joint; thigh -z);
* the **method** of each limb (``SWING``, ``SEQ``, ``FRAME``: :mod:`imitate_eval.limb_kernels`)
  from where its twist joint sits, the branch of every pair from the joint limits (the half-turn
  of solutions that holds the middle of the joint's range), the ankle rule;
* the **initial posture** (the paper's, Section 3.2: arms and legs pointing down, twists 0) in
  the robot's own angles, the keypoints and link frames the rest of the pipeline draws with, and
  each link's direction in its own frame (the similarity's link vectors).

A structure the mapping cannot handle (a twist between the two joints that point a link, joints
of one limb that are not on one chain, a prismatic joint in a role) is a one-line
:class:`~imitate_eval.errors.RobotModelError` naming the joints.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pinocchio as pin

from . import limb_kernels as lk
from .errors import RobotModelError
from .robot_description import ROLE_INDEX

SIDES = ("L", "R")
_KINECT_SIDE = {"L": "Left", "R": "Right"}

#: The limbs, in the kernel's block order: (side, kind, pointing roles, twist, bend, distal).
LIMB_ROLES = {
    "arm": (("ShoulderPitch", "ShoulderRoll"), "ElbowYaw", "ElbowRoll"),
    "leg": (("HipRoll", "HipPitch"), "HipYaw", "KneePitch"),
}
_KINECT_POINTS = {"arm": ("Shoulder", "Elbow", "Wrist"), "leg": ("Hip", "Knee", "Ankle")}
_LINK_NAMES = {"arm": ("UpperArm", "LowerArm"), "leg": ("Thigh", "Tibia")}

#: Axes this close (cosine) count as parallel, perpendicular below its complement.
_PARALLEL = 1.0 - 1e-9
_ORTHO_TOL = 1e-9


def _unit(v: np.ndarray) -> np.ndarray:
    return np.asarray(v, dtype=float) / float(np.linalg.norm(v))


def pair_constants(a1: np.ndarray, a2: np.ndarray, d: np.ndarray, lower: float,
                   upper: float) -> np.ndarray:
    """The constants of ``limb_kernels.pair`` for ``R(a1, t1) R(a2, t2) d``: ``A``, ``B``,
    ``phi`` of ``a1 . R(a2, t2) d = A + B cos(t2 - phi)``, the branch ``sigma`` (the half-turn of
    ``t2 = phi + sigma delta``, delta in [0, pi], that holds the middle of ``t2``'s range
    ``[lower, upper]``), whether the pair is orthonormal (A = 0, B = 1: the exact atan2
    form), and ``cos phi``, ``sin phi``."""
    a1, a2, d = _unit(a1), _unit(a2), _unit(d)
    along = float(a2 @ d)
    d_perp = d - along * a2
    big_a = along * float(a1 @ a2)
    c, s = float(a1 @ d_perp), float(a1 @ np.cross(a2, d_perp))
    big_b = math.hypot(c, s)
    if big_b < 1e-9:
        raise ValueError("the first axis is parallel to the second and to the link")
    phi = math.atan2(s, c)
    middle = 0.5 * (lower + upper) if np.isfinite(lower) and np.isfinite(upper) else 0.0
    offset = (middle - phi + math.pi) % (2.0 * math.pi) - math.pi
    sigma = 1.0 if offset >= 0.0 else -1.0
    ortho = 1.0 if abs(big_a) < _ORTHO_TOL and abs(big_b - 1.0) < _ORTHO_TOL else 0.0
    # Exact zeros and ones where the axes are the basis vectors (NAO): the kernel's arithmetic
    # then repeats NAO's own formulas term for term.
    # cos phi and sin phi: the kernel turns cos and sin of delta into those of t2 without
    # trigonometry (exactly 0 and +-1 on NAO's axes).
    return np.array([0.0 if ortho else big_a, 1.0 if ortho else big_b, phi, sigma, ortho,
                     c / big_b, s / big_b])


def _clean(v: np.ndarray) -> np.ndarray:
    """Round components within 1e-12 of 0 or +-1 to them (URDF axes through rpy rotations)."""
    v = np.asarray(v, dtype=float).copy()
    for target in (0.0, 1.0, -1.0):
        v[np.abs(v - target) < 1e-12] = target
    return v


@dataclass(frozen=True)
class Limb:
    """One limb of the robot as the mapping sees it (all vectors in the body frame, zero
    posture)."""

    block: int
    side: str                       # "L" or "R"
    kind: str                       # "arm" or "leg"
    method: int                     # limb_kernels.SWING, SEQ or FRAME
    chain: tuple[str, ...]          # the limb's pointing roles, in chain order, bend last
    pair: tuple[str, str]           # the two roles that point the first link, chain order
    twist: str | None
    bend: str
    axes: dict[str, np.ndarray]     # role -> unit axis
    d1: np.ndarray                  # first link's direction
    d2: np.ndarray                  # second link's direction
    ankles: tuple[str, str] | None  # chain order
    link_role: str                  # the role whose child link is the first link
    distal_joint: str               # the joint at the second link's end (wrist, ankle)
    flex: float = 1.0               # sign of the bend's flexion (SWING, FRAME)
    psi0: float = 0.0               # the zero posture's bend angle (SWING, FRAME)

    @property
    def parent_part(self) -> str:
        return "upper" if self.kind == "arm" else "lower"

    @property
    def links(self) -> tuple[str, str]:
        first, second = _LINK_NAMES[self.kind]
        return f"{self.side}{first}", f"{self.side}{second}"

    @property
    def kinect_points(self) -> tuple[str, str, str]:
        return tuple(f"{p}{_KINECT_SIDE[self.side]}" for p in _KINECT_POINTS[self.kind])


@dataclass(frozen=True)
class RobotStructure:
    """Everything the generic GA-LVVJ needs of one robot (built by :func:`analyse`).

    Attributes:
        limbs: left arm, right arm, left leg, right leg (:class:`Limb`).
        head: ``(yaw role or None, pitch role or None)``; ``head_signs`` bring the angles to
            NAO's convention (yaw to the left, pitch forward positive).
        waist: the waist roles in chain order.
        spec: ``(N_BLOCKS, SPEC_WIDTH)`` the kernel's constants.
        initial_roles: ``(N_ROLES,)`` the initial posture per role (0 for absent roles).
        initial_bend_axes: ``(4, 3)`` the limbs' bend axes in that posture.
        body_rotation: ``(3, 3)`` the body frame's axes (columns) in the URDF root frame.
        link_axes: link name -> its direction in its own frame (for the similarity).
        link_roles: link name -> the role whose child link it is (``Torso``/``Pelvis``: the
            role whose parent link it is), see :attr:`link_is_parent`.
        keypoint_roles: keypoint name -> role whose joint centre it is.
    """

    limbs: tuple[Limb, ...]
    head: tuple[str | None, str | None]
    head_signs: tuple[float, float]
    waist: tuple[str, ...]
    spec: np.ndarray
    initial_roles: np.ndarray
    initial_bend_axes: np.ndarray
    body_rotation: np.ndarray
    link_axes: dict[str, np.ndarray]
    link_roles: dict[str, str]
    link_is_parent: dict[str, bool] = field(default_factory=dict)

    def limb(self, side: str, kind: str) -> Limb:
        return self.limbs[(0 if kind == "arm" else 2) + SIDES.index(side)]


class _Model:
    """A Pinocchio model at the zero posture: joint axes, centres and the tree."""

    def __init__(self, model: pin.Model, q_zero: np.ndarray) -> None:
        self.model = model
        data = model.createData()
        pin.computeJointJacobians(model, data, q_zero)
        pin.framesForwardKinematics(model, data, q_zero)
        self.data = data

    def jid(self, joint: str) -> int:
        return self.model.getJointId(joint)

    def axis(self, joint: str) -> np.ndarray:
        jid = self.jid(joint)
        column = self.data.J[3:, self.model.idx_vs[jid]]
        return np.array(column, dtype=float)

    def centre(self, joint: str) -> np.ndarray:
        return np.array(self.data.oMi[self.jid(joint)].translation, dtype=float)

    def ancestors(self, joint: str) -> list[int]:
        out, j = [], self.jid(joint)
        while j > 0:
            out.append(j)
            j = self.model.parents[j]
        return out

    def below(self, joint: str) -> list[int]:
        """Joints in the subtree below ``joint`` (not itself), depth first."""
        root = self.jid(joint)
        return [j for j in range(1, self.model.njoints) if j != root
                and root in self._chain(j)]

    def _chain(self, j: int) -> list[int]:
        out = []
        while j > 0:
            out.append(j)
            j = self.model.parents[j]
        return out


def _fail(message: str, source: Path | None) -> RobotModelError:
    return RobotModelError(message, path=source)


def _chain_order(m: _Model, roles: Mapping[str, str], names: list[str],
                 source: Path | None) -> list[str]:
    """``names`` (roles) sorted root to tip; an error unless they lie on one chain."""
    joints = [roles[n] for n in names]
    depth = {n: len(m.ancestors(roles[n])) for n in names}
    ordered = sorted(names, key=lambda n: depth[n])
    for a, b in zip(ordered, ordered[1:], strict=False):
        if m.jid(roles[a]) not in m.ancestors(roles[b]):
            raise _fail(f"[roles] the joints {', '.join(joints)} ({', '.join(names)}) must lie "
                        f"on one chain of the URDF, each the parent of the next", source)
    return ordered


def _body_rotation(m: _Model, roles: Mapping[str, str], source: Path | None) -> np.ndarray:
    """The body frame's axes in the root frame: z the root's z, y from the right shoulder to the
    left one (made horizontal), x = y x z."""
    left = m.centre(roles["LShoulderRoll"]) + m.centre(roles["LShoulderPitch"])
    right = m.centre(roles["RShoulderRoll"]) + m.centre(roles["RShoulderPitch"])
    z = np.array([0.0, 0.0, 1.0])
    y = (left - right) - float((left - right) @ z) * z
    if np.linalg.norm(y) < 1e-6:
        raise _fail("the left and right shoulder joints sit at the same place", source)
    y = _clean(_unit(y))
    x = _clean(np.cross(y, z))
    hips = m.centre(roles["LHipPitch"]) + m.centre(roles["RHipPitch"])
    knees = m.centre(roles["LKneePitch"]) + m.centre(roles["RKneePitch"])
    if float((hips - knees) @ z) <= 0.0:
        raise _fail("the URDF's root z axis does not point up (the knees are not below the "
                    "hips at the zero posture)", source)
    return np.column_stack([x, y, z])


def _distal_point(m: _Model, joint: str, direction: np.ndarray, body: np.ndarray,
                  minimum_m: float = 0.01) -> tuple[int, np.ndarray] | None:
    """The first joint below ``joint`` whose centre lies at least ``minimum_m`` along
    ``direction`` (body frame) from ``joint``'s centre: ``(joint id, centre in the world)``."""
    start = m.centre(joint)
    for jid in m.below(joint):
        centre = np.array(m.data.oMi[jid].translation, dtype=float)
        if float(body.T @ (centre - start) @ direction) >= minimum_m:
            return jid, centre
    return None


def _limb(m: _Model, roles: Mapping[str, str], side: str, kind: str, block: int,
          body: np.ndarray, limits: Mapping[str, tuple[float, float]],
          source: Path | None) -> tuple[Limb, np.ndarray]:
    pointing, twist_name, bend_name = LIMB_ROLES[kind]
    pair_roles = [f"{side}{r}" for r in pointing]
    twist = f"{side}{twist_name}" if f"{side}{twist_name}" in roles else None
    bend = f"{side}{bend_name}"
    chain = _chain_order(m, roles, pair_roles + ([twist] if twist else []) + [bend], source)
    if chain[-1] != bend:
        raise _fail(f"[roles] {bend} ({roles[bend]}) must come after the joints that point "
                    f"the {'upper arm' if kind == 'arm' else 'thigh'} in the URDF's chain",
                    source)
    ordered_pair = tuple(r for r in chain if r in pair_roles)
    if twist is not None and chain.index(twist) == 1:
        raise _fail(f"[roles] {twist} ({roles[twist]}) sits between {ordered_pair[0]} and "
                    f"{ordered_pair[1]}: a twist between the two joints that point a link is "
                    f"not supported", source)
    axes = {}
    for role in chain:
        axis = body.T @ m.axis(roles[role])
        if np.linalg.norm(axis) < 0.5:
            raise _fail(f"[roles] {role} = {roles[role]!r}: a role needs a revolute joint",
                        source)
        axes[role] = _clean(_unit(axis))
    start, end = m.centre(roles[ordered_pair[1]]), m.centre(roles[bend])
    chord = body.T @ (end - start)
    if np.linalg.norm(chord) < 1e-6:
        raise _fail(f"[roles] {roles[ordered_pair[1]]} and {roles[bend]} sit at the same place: "
                    f"no link between them", source)
    if twist is not None:   # the link points along the axis it turns about
        d1 = axes[twist] * (1.0 if float(axes[twist] @ chord) >= 0.0 else -1.0)
    else:
        d1 = _clean(_unit(chord))
    # The second link: along the next twist joint's axis (the wrist's) where there is one,
    # else to the next joint along it.
    distal_role = f"{side}WristYaw" if kind == "arm" else f"{side}AnklePitch"
    if kind == "arm" and distal_role in roles:
        axis = _clean(_unit(body.T @ m.axis(roles[distal_role])))
        far = _distal_point(m, roles[bend], axis, body) or _distal_point(m, roles[bend], -axis,
                                                                          body)
        if far is None:
            raise _fail(f"[roles] nothing below {roles[bend]} to give the forearm a length",
                        source)
        d2 = axis * (1.0 if float(axis @ (body.T @ (far[1] - end))) >= 0.0 else -1.0)
    elif kind == "leg" and distal_role in roles:
        d2 = _clean(_unit(body.T @ (m.centre(roles[distal_role]) - end)))
    else:
        far = None
        for jid in m.below(roles[bend]):
            centre = np.array(m.data.oMi[jid].translation, dtype=float)
            if np.linalg.norm(centre - end) >= 0.01:
                far = centre
                break
        if far is None:
            raise _fail(f"[roles] nothing below {roles[bend]} to give the "
                        f"{'forearm' if kind == 'arm' else 'tibia'} a direction", source)
        d2 = _clean(_unit(body.T @ (far - end)))

    distal = None
    if distal_role in roles and float(d2 @ (body.T @ (m.centre(roles[distal_role]) - end))) >= 0.01:
        distal = roles[distal_role]
    else:
        found = _distal_point(m, roles[bend], d2, body)
        if found is None:
            raise _fail(f"[roles] no joint below {roles[bend]} at the end of the "
                        f"{'forearm' if kind == 'arm' else 'tibia'}", source)
        distal = m.model.names[found[0]]
    lo, hi = limits[roles[bend]]
    a_b = axes[bend]
    psi0 = math.atan2(float(a_b @ np.cross(d1, d2)), float(d1 @ d2))
    middle = 0.5 * (lo + hi) if np.isfinite(lo) and np.isfinite(hi) else 0.0
    flex = 1.0 if middle + psi0 >= 0.0 else -1.0
    if twist is None:
        method = lk.SWING
    elif chain.index(twist) == 0:
        method = lk.FRAME
    else:
        method = lk.SEQ
    ankles = None
    if kind == "leg" and f"{side}AnklePitch" in roles:
        ankles = tuple(_chain_order(m, roles, [f"{side}AnklePitch", f"{side}AnkleRoll"], source))
        if m.jid(roles[bend]) not in m.ancestors(roles[ankles[0]]):
            raise _fail(f"[roles] the ankle joints must lie below {roles[bend]}", source)
        for role in ankles:
            axes[role] = _clean(_unit(body.T @ m.axis(roles[role])))
    link_role = chain[2] if method == lk.FRAME else ordered_pair[1]
    limb = Limb(block, side, kind, method, tuple(chain), ordered_pair, twist, bend, axes,
                _clean(d1), _clean(d2), ankles, link_role, distal, flex, psi0)
    return limb, _limb_row(limb, roles, limits, source)


def _limb_row(limb: Limb, roles: Mapping[str, str], limits: Mapping[str, tuple[float, float]],
              source: Path | None) -> np.ndarray:
    row = np.zeros(lk.SPEC_WIDTH)
    slot = {role: float(ROLE_INDEX[role]) for role in limb.axes}
    row[lk.L_METHOD] = limb.method
    row[lk.L_LEG] = 1.0 if limb.kind == "leg" else 0.0
    row[lk.L_SIDE] = SIDES.index(limb.side)
    row[lk.L_S1], row[lk.L_S2] = slot[limb.pair[0]], slot[limb.pair[1]]
    row[lk.L_TW] = slot[limb.twist] if limb.twist else -1.0
    row[lk.L_B] = slot[limb.bend]
    from .skeleton import JOINT_INDEX

    for k, point in enumerate(limb.kinect_points):
        row[lk.L_P0 + k] = JOINT_INDEX[point]
    zero = np.zeros(3)
    for k, role in enumerate((limb.pair[0], limb.pair[1], limb.twist, limb.bend)):
        row[lk.L_AX + 3 * k:lk.L_AX + 3 * k + 3] = limb.axes[role] if role else zero
    row[lk.L_D1:lk.L_D1 + 3], row[lk.L_D2:lk.L_D2 + 3] = limb.d1, limb.d2
    lim = {role: limits[roles[role]] for role in limb.axes}

    def constants(a1, a2, d, second):
        try:
            return pair_constants(a1, a2, d, *lim[second])
        except ValueError:
            raise _fail(f"[roles] {roles[limb.pair[0]]}, {roles[limb.pair[1]]}: the two axes "
                        f"are parallel", source) from None

    row[lk.L_PAIR1:lk.L_PAIR1 + lk.PAIR_SIZE] = constants(
        limb.axes[limb.pair[0]], limb.axes[limb.pair[1]], limb.d1, limb.pair[1])
    if limb.method == lk.SEQ:
        row[lk.L_PAIR2:lk.L_PAIR2 + lk.PAIR_SIZE] = constants(
            limb.axes[limb.twist], limb.axes[limb.bend], limb.d2, limb.bend)
    row[lk.L_FLEX], row[lk.L_PSI0] = limb.flex, limb.psi0
    row[lk.L_ESLOT:lk.L_ESLOT + 3] = -1.0
    if limb.method == lk.FRAME:
        e = [limb.axes[r] for r in limb.chain[:3]]
        a_b = limb.axes[limb.bend]
        d1 = limb.d1 - float(limb.d1 @ a_b) * a_b
        d1 = _unit(d1)
        triad = np.column_stack([d1, a_b, np.cross(d1, a_b)])   # T0
        v3 = _unit(np.cross(e[2], [1.0, 0.0, 0.0]) if abs(e[2][0]) < 0.9
                   else np.cross(e[2], [0.0, 1.0, 0.0]))
        for k in range(3):
            row[lk.L_E + 3 * k:lk.L_E + 3 * k + 3] = e[k]
            row[lk.L_ESLOT + k] = slot[limb.chain[k]]
        row[lk.L_EPAIR:lk.L_EPAIR + lk.PAIR_SIZE] = constants(e[0], e[1], e[2], limb.chain[1])
        row[lk.L_EC3:lk.L_EC3 + 3] = triad.T @ e[2]
        row[lk.L_ECV:lk.L_ECV + 3] = triad.T @ v3
        row[lk.L_EV3:lk.L_EV3 + 3] = v3
    row[lk.L_ANKLE] = lk.ANKLE_NONE
    if limb.ankles is not None:
        row[lk.L_A1], row[lk.L_A2] = slot[limb.ankles[0]], slot[limb.ankles[1]]
        linear = _linear_ankles(limb)
        row[lk.L_LIN:lk.L_LIN + 12] = -1.0
        if linear is not None:
            row[lk.L_ANKLE] = lk.ANKLE_LINEAR
            for k, terms in enumerate(linear):
                for t, (role, coefficient) in enumerate(terms):
                    row[lk.L_LIN + 6 * k + 2 * t] = slot[role]
                    row[lk.L_LIN + 6 * k + 2 * t + 1] = coefficient
        else:
            row[lk.L_ANKLE] = lk.ANKLE_PAIR
            a1, a2 = limb.axes[limb.ankles[0]], limb.axes[limb.ankles[1]]
            sole = np.array([0.0, 0.0, 1.0])
            row[lk.L_ANK_AX:lk.L_ANK_AX + 3] = a1
            row[lk.L_ANK_AX + 3:lk.L_ANK_AX + 6] = a2
            row[lk.L_ANK_AX + 6:lk.L_ANK_AX + 9] = sole
            try:
                row[lk.L_ANK_PAIR:lk.L_ANK_PAIR + lk.PAIR_SIZE] = pair_constants(
                    a1, a2, sole, *lim[limb.ankles[1]])
            except ValueError:
                raise _fail(f"[roles] the ankle axes of {roles[limb.ankles[0]]} and "
                            f"{roles[limb.ankles[1]]} cannot level the sole", source) from None
            if limb.method == lk.SWING:
                row[lk.L_ESLOT:lk.L_ESLOT + 3] = -1.0
    return row


def _linear_ankles(limb: Limb) -> tuple[tuple[tuple[str, float], ...], ...] | None:
    """``AnklePitch = -(HipPitch + KneePitch)``, ``AnkleRoll = -HipRoll`` in general: where the
    chain (after a twist at its start) is a, b, b then b, a (ankle axes repeating the pair's in
    reverse, the knee parallel to the second), each ankle angle undoes the angles about its
    axis, and the sole stays level. The terms (role, axis . ankle axis), or None."""
    if limb.method == lk.SEQ:
        return None
    a, b = limb.axes[limb.pair[0]], limb.axes[limb.pair[1]]
    first, second = (limb.axes[r] for r in limb.ankles)
    knee = limb.axes[limb.bend]
    parallel = [abs(float(x @ y)) > _PARALLEL for x, y in ((knee, b), (first, b), (second, a))]
    if not all(parallel):
        return None
    return ((( limb.pair[1], float(b @ first)), (limb.bend, float(knee @ first))),
            ((limb.pair[0], float(a @ second)),))


def _initial_roles(limbs: tuple[Limb, ...], spec: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The paper's initial posture (arms and legs pointing down, every twist 0) in role angles,
    and the limbs' bend axes there."""
    angles = np.zeros(lk.N_ROLES)
    weights = np.ones(lk.N_ROLES)
    bend_axes = np.zeros((4, 3))
    down = (0.0, 0.0, -1.0)
    for limb in limbs:
        row = spec[limb.block]
        a = {role: tuple(float(x) for x in v) for role, v in limb.axes.items()}
        d1, d2 = tuple(map(float, limb.d1)), tuple(map(float, limb.d2))
        slot = {role: ROLE_INDEX[role] for role in limb.axes}
        bend_axes[limb.block] = limb.axes[limb.bend]
        if limb.method == lk.FRAME:
            angles[slot[limb.bend]] = -limb.psi0
        else:
            t1, t2, _ = lk.pair(a[limb.pair[0]], a[limb.pair[1]], d1, row, lk.L_PAIR1, down)
            angles[slot[limb.pair[0]]], angles[slot[limb.pair[1]]] = t1, t2
            back = lk.rotate(a[limb.pair[1]], -t2, lk.rotate(a[limb.pair[0]], -t1, down))
            angles[slot[limb.bend]] = lk.subproblem1(a[limb.bend], d2, back)
        if limb.ankles is not None:
            lk._ankles(row, angles, weights)
    return angles, bend_axes


def _head_and_waist(m: _Model, roles: Mapping[str, str], body: np.ndarray,
                    limits: Mapping[str, tuple[float, float]], source: Path | None):
    """The head and waist rows of the spec, the head's roles and signs, the waist's roles."""
    head_row = np.zeros(lk.SPEC_WIDTH)
    head_row[lk.H_YAW] = head_row[lk.H_PITCH] = -1.0
    signs = [1.0, 1.0]
    present = [r for r in ("HeadYaw", "HeadPitch") if r in roles]
    if present:
        _chain_order(m, roles, present, source)
    for k, (role, reference) in enumerate((("HeadYaw", np.array([0.0, 0.0, 1.0])),
                                           ("HeadPitch", np.array([0.0, 1.0, 0.0])))):
        if role not in roles:
            continue
        axis = _clean(_unit(body.T @ m.axis(roles[role])))
        if abs(float(axis @ reference)) < _PARALLEL:
            raise _fail(f"[roles] {role} = {roles[role]!r}: its axis {np.round(axis, 3)} is not "
                        f"along the body's {'z' if k == 0 else 'y'} axis", source)
        signs[k] = 1.0 if float(axis @ reference) > 0.0 else -1.0
        head_row[lk.H_YAW + k] = ROLE_INDEX[role]
        if role == "HeadPitch":
            head_row[lk.H_PITCH_AXIS:lk.H_PITCH_AXIS + 3] = axis * signs[k]
    waist_roles = [r for r in ("WaistYaw", "WaistRoll", "WaistPitch") if r in roles]
    waist_row = np.zeros(lk.SPEC_WIDTH)
    waist = tuple(_chain_order(m, roles, waist_roles, source)) if waist_roles else ()
    waist_row[lk.W_COUNT] = len(waist)
    waist_row[lk.W_SLOTS:lk.W_SLOTS + 3] = -1.0
    axes = []
    for k, role in enumerate(waist):
        axis = _clean(_unit(body.T @ m.axis(roles[role])))
        axes.append(axis)
        waist_row[lk.W_SLOTS + k] = ROLE_INDEX[role]
        waist_row[lk.W_AXES + 3 * k:lk.W_AXES + 3 * k + 3] = axis
    if len(waist) == 3:
        waist_row[lk.W_PAIR:lk.W_PAIR + lk.PAIR_SIZE] = pair_constants(
            axes[0], axes[1], axes[2], *limits[roles[waist[1]]])
        v3 = _unit(np.cross(axes[2], [1.0, 0.0, 0.0]) if abs(axes[2][0]) < 0.9
                   else np.cross(axes[2], [0.0, 1.0, 0.0]))
        waist_row[lk.W_V3:lk.W_V3 + 3] = v3
    head = tuple(r if r in roles else None for r in ("HeadYaw", "HeadPitch"))
    return head_row, waist_row, head, tuple(signs), waist


def analyse(model: pin.Model, q_zero: np.ndarray, roles: Mapping[str, str],
            limits: Mapping[str, tuple[float, float]],
            source: Path | None = None) -> RobotStructure:
    """The :class:`RobotStructure` of a model at its zero posture ``q_zero`` (full
    configuration), with ``roles`` (role -> joint) and ``limits`` (joint -> (lower, upper))."""
    m = _Model(model, q_zero)
    body = _body_rotation(m, roles, source)
    spec = np.zeros((lk.N_BLOCKS, lk.SPEC_WIDTH))
    limbs = []
    for block, (kind, side) in enumerate((("arm", "L"), ("arm", "R"), ("leg", "L"),
                                          ("leg", "R"))):
        limb, row = _limb(m, roles, side, kind, block, body, limits, source)
        limbs.append(limb)
        spec[block] = row
    head_row, waist_row, head, signs, waist = _head_and_waist(m, roles, body, limits, source)
    spec[lk.BLOCK_HEAD], spec[lk.BLOCK_WAIST] = head_row, waist_row
    limbs = tuple(limbs)
    initial, bend_axes = _initial_roles(limbs, spec)
    link_axes = {"Torso": np.array([0.0, 0.0, 1.0]), "Head": np.array([0.0, 0.0, 1.0])}
    link_roles: dict[str, str] = {}
    link_is_parent: dict[str, bool] = {}
    for limb in limbs:
        first, second = limb.links
        link_axes[first], link_axes[second] = limb.d1.copy(), limb.d2.copy()
        link_roles[first], link_roles[second] = limb.link_role, limb.bend
    left_arm, left_leg = limbs[0], limbs[2]
    link_roles["Torso"] = left_arm.chain[0]
    link_is_parent["Torso"] = True
    leg_first = left_leg.chain[0]
    if "LHipYawPitch" in roles:
        leg_first = _chain_order(m, roles, ["LHipYawPitch", leg_first], source)[0]
    link_roles["Pelvis"] = leg_first
    link_is_parent["Pelvis"] = True
    head_roles = [r for r in head if r is not None]
    if head_roles:
        link_roles["Head"] = _chain_order(m, roles, head_roles, source)[-1]
    else:
        link_roles["Head"] = left_arm.chain[0]
        link_is_parent["Head"] = True
    return RobotStructure(limbs=limbs, head=head, head_signs=signs, waist=waist, spec=spec,
                          initial_roles=initial, initial_bend_axes=bend_axes,
                          body_rotation=body, link_axes=link_axes, link_roles=link_roles,
                          link_is_parent=link_is_parent)


def _torso_side(side: str):
    from .mapping import SIDES as MAPPING_SIDES

    return MAPPING_SIDES[SIDES.index(side)]


def _role_table(structure: RobotStructure, roles: set[str], torso_items, limb_items,
                head_items: tuple) -> dict[str, tuple]:
    """Role -> what its angle depends on: ``torso_items(part, side)`` of the torso frame its
    limb hangs from, then ``limb_items(p0, p1, p2)`` (the first link's, the second's) as the
    role needs them; the head's own ``head_items``."""
    table: dict[str, tuple] = {}
    for limb in structure.limbs:
        own, other = limb_items(*limb.kinect_points)
        first = torso_items(limb.parent_part, _torso_side(limb.side)) + own
        both = first + other
        for role in limb.pair:
            table[role] = both if limb.method == lk.FRAME else first
        for role in (limb.twist, limb.bend):
            if role is not None:
                table[role] = both
        if limb.ankles is not None:
            linear = _linear_ankles(limb)
            for k, role in enumerate(limb.ankles):
                table[role] = (sum((table[r] for r, _ in linear[k]), ()) if linear is not None
                               else both)
    table["HeadPitch"] = torso_items("head", None) + head_items
    lower = sum((torso_items("lower", _torso_side(s)) for s in SIDES), ())
    for role in structure.waist:
        table[role] = torso_items("head", None) + lower
    return {role: tuple(dict.fromkeys(items)) for role, items in table.items() if role in roles}


def role_points(structure: RobotStructure, roles: set[str],
                torso: str) -> dict[str, tuple[str, ...]]:
    """Role -> the Kinect points its angle depends on, for one torso variant (as
    ``mapping.JOINT_POINTS`` for NAO's canonical joints; roles that depend on none: ``()``)."""
    from .mapping import _frame_points

    table = _role_table(structure, roles, lambda part, side: _frame_points(torso, part, side),
                        lambda p0, p1, p2: ((p0, p1), (p2,)), ("Neck", "Head"))
    return {role: table.get(role, ()) for role in roles}


def role_links(structure: RobotStructure, roles: set[str],
               torso: str) -> dict[str, tuple[tuple[str, str], ...]]:
    """Role -> the link vectors (from, to) deciding its angle (as ``mapping.JOINT_LINKS``):
    a target may jump further than ``max_jump_rad`` only where one of them turned fast."""
    from .mapping import _torso_links

    return _role_table(structure, roles, lambda part, side: _torso_links(torso, part, side),
                       lambda p0, p1, p2: (((p0, p1),), ((p1, p2),)), (("Neck", "Head"),))


def decided_roles(structure: RobotStructure) -> tuple[str, ...]:
    """The roles GA-LVVJ decides from link vectors (not held, not a hand, not derived feet, not
    the head): what ``MappingResult.valid`` requires, with the head."""
    out = []
    for limb in structure.limbs:
        out += [r for r in limb.chain]
    return tuple(out) + structure.waist


def solution_ranges(structure: RobotStructure, roles: Mapping[str, str],
                    limits: Mapping[str, tuple[float, float]]) -> dict[str, tuple[float, float]]:
    """Role -> the part of its joint's range in which the mapping returns its angle.

    A pair of joints that points a link has two solutions for most directions (the second
    angle ``phi + delta`` or ``phi - delta``, the first turned by a half-turn). The mapping takes
    the half-turn of the second joint's solutions that holds the middle of its range
    (:func:`pair_constants`); where a range is wider than that half-turn (Unitree G1's hip roll,
    -0.52 .. 2.97 rad), the angles beyond it point the link as an angle inside it does, and are
    never returned. This gives, for each pair's second role, its limits ``limits[joint]``
    intersected with that half-turn; every other role keeps its joint's limits.
    """
    out = {role: limits[joint] for role, joint in roles.items()}
    from .robot_description import ROLES

    def narrow(slot: float, row: np.ndarray, offset: int) -> None:
        if slot < 0:
            return
        role = ROLES[int(slot)]
        phi, sigma = float(row[offset + 2]), float(row[offset + 3])
        start, end = (phi, phi + math.pi) if sigma > 0 else (phi - math.pi, phi)
        lo, hi = out[role]
        best = (lo, lo)
        for turn in (-2.0 * math.pi, 0.0, 2.0 * math.pi):
            a, b = max(lo, start + turn), min(hi, end + turn)
            if b - a > best[1] - best[0]:
                best = (a, b)
        out[role] = best

    for limb in structure.limbs:
        row = structure.spec[limb.block]
        if limb.method == lk.FRAME:
            narrow(row[lk.L_ESLOT + 1], row, lk.L_EPAIR)
        else:
            narrow(row[lk.L_S2], row, lk.L_PAIR1)
        if limb.method == lk.SEQ:
            narrow(row[lk.L_B], row, lk.L_PAIR2)
        if int(row[lk.L_ANKLE]) == lk.ANKLE_PAIR:
            narrow(row[lk.L_A2], row, lk.L_ANK_PAIR)
    waist = structure.spec[lk.BLOCK_WAIST]
    if int(waist[lk.W_COUNT]) == 3:
        narrow(waist[lk.W_SLOTS + 1], waist, lk.W_PAIR)
    return out
