"""Robot models on Pinocchio: NAO H25 V5 built in, other presets from example-robot-data, a URDF.

A :class:`Robot` wraps a Pinocchio model with a free-flyer root and exposes everything in the
*independent* coordinates: a joint that mimics another (NAO's RHipYawPitch follows LHipYawPitch,
one motor for both) has no coordinate of its own. With ``n`` independent joints,

* ``q`` (nq = 7 + n): base position in the world (m), base orientation as a unit quaternion
  (x, y, z, w), then the joint angles (rad; NAO's L/RHand are an opening fraction 0..1);
* ``v`` (nv = 6 + n): base linear and angular velocity in the base frame (m/s, rad/s; Pinocchio's
  free-flyer convention), then the joint velocities.

Pinocchio itself is given the full configuration, in which a mimic joint's angle is
``multiplier * master + offset``; its Jacobians are folded back onto the independent
coordinates with the matrix :attr:`Robot.velocity_map` (J_independent = J_full @ S), which for
NAO adds the RHipYawPitch column to the LHipYawPitch one (facts sheet §1.1).

The mapping stage computes angles named as NAO joints (GA-LVVJ, paper Section 3.2); on another
robot ``Robot.canonical`` says which of its joints plays each part and with which sign.
"""

from __future__ import annotations

import contextlib
import os
import sys
import tempfile
import xml.etree.ElementTree as ET
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin

from .errors import RobotModelError
from .mapping import CANONICAL_JOINTS
from .qp_kernels import integrate_configuration
from .robot_description import (
    PRESETS,
    RobotDescription,
    aldebaran_description,
    check_roles,
    preset_description,
    preset_error,
    read_description,
)

_LOCAL_WORLD_ALIGNED = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED

# CANONICAL_JOINTS (imported above): the joint names GA-LVVJ produces, NAO's names and signs.

KEYPOINT_NAMES = ("LShoulder", "LElbow", "LWrist", "RShoulder", "RElbow", "RWrist",
                  "LHip", "LKnee", "LAnkle", "RHip", "RKnee", "RAnkle",
                  "Neck", "Head", "LSole", "RSole")

LINK_NAMES = ("Torso", "LUpperArm", "LLowerArm", "LThigh", "LTibia",
              "RUpperArm", "RLowerArm", "RThigh", "RTibia", "Head")

#: The Head keypoint sits this far above the last head joint along the head's z axis (m).
HEAD_POINT_ABOVE_HEAD_PITCH_M = 0.08

#: Link frames used only as the mother frame of others (the LLF's): the thighs' (the pelvis,
#: which a waist turns apart from the torso).
MOTHER_LINK_NAMES = ("Pelvis",)

Rectangle = tuple[float, float, float, float]


def load_robot(name_or_path: str | Path) -> Robot:
    """The robot of a preset name (:data:`PRESETS`), a robot description file (``.toml``) or a
    URDF file.

    A preset or a description names its URDF and says which joint plays each role
    (:mod:`imitate_eval.robot_description`, ``docs/robots.md``). A bare URDF must name its joints
    as Aldebaran does (each joint named after a role plays it) and have ``l_sole`` and ``r_sole``
    links. Raises :class:`RobotModelError` if the name is not a preset and not a readable file,
    or if the robot lacks what the pipeline needs (naming what is missing).
    """
    text = str(name_or_path)
    key = text.strip().lower()
    if not isinstance(name_or_path, Path) and key in PRESETS:
        return Robot(preset_description(key))
    path = Path(name_or_path)
    if not path.is_file():
        raise preset_error(f"unknown robot {text!r} (not a preset and no such file)")
    if path.suffix.lower() == ".toml":
        return Robot(read_description(path))
    xml = _read_text(path)
    facts = _read_urdf_facts(xml, path)
    return Robot(aldebaran_description(path, set(facts.parent_link)), xml)


def _read_text(path: Path) -> str:
    try:
        return path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise RobotModelError(f"cannot read the URDF: {exc}", path=path) from None


def _ancestors(model: pin.Model, joint: str) -> list[int]:
    out, j = [], model.getJointId(joint)
    while j > 0:
        out.append(j)
        j = model.parents[j]
    return out


def _rpy_matrix(rpy: np.ndarray) -> np.ndarray:
    return pin.rpy.rpyToMatrix(*map(float, rpy))


def _floats(text: str | None, n: int, default: float = 0.0) -> np.ndarray:
    if text is None:
        return np.full(n, default)
    values = np.array([float(x) for x in text.split()])
    if values.shape != (n,):
        raise ValueError(f"expected {n} numbers, got {text!r}")
    return values


@dataclass(frozen=True)
class _UrdfFacts:
    """What the project reads from the URDF text itself (Pinocchio drops it)."""

    mimic: dict[str, tuple[str, float, float]]   # joint -> (master, multiplier, offset)
    parent_link: dict[str, str]                  # joint -> parent link
    child_link: dict[str, str]                   # joint -> child link
    sole_boxes: dict[str, Rectangle]             # sole link -> (x_min, x_max, y_min, y_max)
    links: tuple[str, ...] = ()                  # every link, in file order


class _CapturedText:
    def __init__(self) -> None:
        self.data = b""

    def text(self) -> str:
        return self.data.decode("utf-8", "replace")


@contextlib.contextmanager
def _captured_stderr():
    """Capture what C++ code writes to file descriptor 2 (urdfdom prints its parse errors there,
    which would break the tool's one-line error messages)."""
    captured = _CapturedText()
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as sink:
        os.dup2(sink.fileno(), 2)
        try:
            yield captured
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            sink.seek(0)
            captured.data = sink.read()


def _read_urdf_facts(xml: str, path: Path, sole_links: tuple[str, ...] = ("l_sole", "r_sole")
                     ) -> _UrdfFacts:
    try:
        root = ET.fromstring(xml)
    except ET.ParseError as exc:
        raise RobotModelError(f"not a valid URDF (XML error: {exc})", path=path) from None
    if root.tag != "robot":
        raise RobotModelError(f"not a URDF: the root element is <{root.tag}>, not <robot>",
                              path=path)
    mimic, parent_link, child_link = {}, {}, {}
    try:
        for joint in root.iter("joint"):
            name = joint.get("name")
            parent, child = joint.find("parent"), joint.find("child")
            if name is None or parent is None or child is None:
                continue
            parent_link[name] = parent.get("link")
            child_link[name] = child.get("link")
            tag = joint.find("mimic")
            if tag is not None:
                mimic[name] = (tag.get("joint"), float(tag.get("multiplier", "1")),
                               float(tag.get("offset", "0")))
        sole_boxes = {}
        for link in root.iter("link"):
            if link.get("name") not in sole_links:
                continue
            corners = []
            for collision in link.iter("collision"):
                box = collision.find("geometry/box")
                if box is None:
                    continue
                origin = collision.find("origin")
                xyz = _floats(None if origin is None else origin.get("xyz"), 3)
                rpy = _floats(None if origin is None else origin.get("rpy"), 3)
                half = _floats(box.get("size"), 3) / 2.0
                signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1)
                                  for sz in (-1, 1)])
                corners.append(xyz + (signs * half) @ _rpy_matrix(rpy).T)
            if corners:
                pts = np.vstack(corners)
                sole_boxes[link.get("name")] = (float(pts[:, 0].min()), float(pts[:, 0].max()),
                                                float(pts[:, 1].min()), float(pts[:, 1].max()))
    except (ValueError, TypeError) as exc:
        raise RobotModelError(f"malformed URDF value: {exc}", path=path) from None
    links = tuple(link.get("name") for link in root.iter("link") if link.get("name"))
    return _UrdfFacts(mimic, parent_link, child_link, sole_boxes, links)


def _with_sole_frames(xml: str, description: RobotDescription, facts: _UrdfFacts,
                      path: Path) -> str:
    """The URDF text with a fixed link for every sole the description places below a link
    (``[soles] left = { link = ..., xyz = [...] }``), so that each sole is a link of its own."""
    added = [(spec.frame, spec.link, spec.xyz) for spec in description.soles.values()
             if spec.xyz is not None]
    if not added:
        return xml
    root = ET.fromstring(xml)
    for frame, link, xyz in added:
        if link not in facts.links:
            raise RobotModelError(f"[soles]: the URDF has no link {link!r} to put the sole "
                                  f"frame {frame} under", path=description.source or path)
        if frame in facts.links:
            raise RobotModelError(f"[soles]: the URDF already has a link {frame!r}; name the "
                                  f"sole frame otherwise (name = ...)",
                                  path=description.source or path)
        ET.SubElement(root, "link", {"name": frame})
        joint = ET.SubElement(root, "joint", {"name": f"{frame}_fixed", "type": "fixed"})
        ET.SubElement(joint, "parent", {"link": link})
        ET.SubElement(joint, "child", {"link": frame})
        ET.SubElement(joint, "origin", {"xyz": " ".join(repr(v) for v in xyz), "rpy": "0 0 0"})
    return ET.tostring(root, encoding="unicode")


class Robot:
    """A humanoid on Pinocchio, in independent coordinates (see the module docstring).

    Attributes: ``name``, ``urdf_path``, ``model`` (the full Pinocchio model, free-flyer root,
    mimic joints kept as ordinary joints: use :meth:`full_configuration` and
    :attr:`velocity_map` to call Pinocchio on it directly), ``joint_names`` (independent
    actuated joints, in the order of ``q[7:]`` and ``v[6:]``), ``n_joints``, ``nq``, ``nv``,
    ``lower_rad``, ``upper_rad``, ``velocity_limit_rad_s`` (all ``(n_joints,)``; a URDF velocity
    limit of 0 or none means unlimited, ``inf``), ``canonical``, ``sole_frames``,
    ``keypoint_names``, ``link_frames``, ``joint_index``.

    :meth:`update` computes everything for one configuration; the getters read that cache.
    """

    def __init__(self, description: RobotDescription, xml: str | None = None) -> None:
        self.description = description
        self.name = description.name
        self.urdf_path = Path(description.urdf_path)
        if xml is None:
            xml = _read_text(self.urdf_path)
        sole_links = tuple(spec.frame for spec in description.soles.values())
        facts = _read_urdf_facts(xml, self.urdf_path, sole_links)
        xml = _with_sole_frames(xml, description, facts, self.urdf_path)
        with _captured_stderr() as parser_messages:
            try:
                model = pin.buildModelFromXML(xml, pin.JointModelFreeFlyer())
            except (RuntimeError, ValueError) as exc:
                error = exc
            else:
                error = None
        if error is not None:
            message = " ".join(str(error).split())
            detail = parser_messages.text().strip().splitlines()
            if detail:  # urdfdom's own first line says what it did not like
                message += f" ({' '.join(detail[0].split())})"
            raise RobotModelError(f"Pinocchio cannot build the URDF: {message}",
                                  path=self.urdf_path)
        self._build_coordinates(model, facts)
        self._build_canonical(description)
        self._build_structure(model)
        self._add_pipeline_frames(model, facts)
        self.model = model
        self._data = model.createData()
        self._batch_data = model.createData()
        self._frame_ids: dict[str, int] = {}
        self._jacobian_rows: dict[int, np.ndarray] = {}
        self._frame_id_tuples: dict[tuple[str, ...], tuple[int, ...]] = {}
        self._build_support(description)
        self.update(self.configuration(self.initial_joint_angles()))

    # ----------------------------------------------------------------------------- building

    def _fail(self, message: str) -> RobotModelError:
        return RobotModelError(message, path=self.urdf_path)

    def _build_coordinates(self, model: pin.Model, facts: _UrdfFacts) -> None:
        names = list(model.names)
        full_joints = names[2:]     # 0 = universe, 1 = the free-flyer root
        for jid, jname in enumerate(full_joints, start=2):
            if model.nqs[jid] != 1 or model.nvs[jid] != 1:
                raise self._fail(f"joint {jname}: only 1-DOF revolute or prismatic joints are "
                                 f"supported (continuous, planar and floating are not)")
        for jname, (master, _, _) in facts.mimic.items():
            if master not in full_joints:
                raise self._fail(f"joint {jname} mimics {master!r}, which is not a moving joint")
            if master in facts.mimic:
                raise self._fail(f"joint {jname} mimics {master}, which is itself a mimic joint")
        independent = [j for j in full_joints if j not in facts.mimic]
        if not independent:
            raise self._fail("the URDF has no actuated joint")
        self.joint_names = tuple(independent)
        self.joint_index = {j: k for k, j in enumerate(independent)}
        self.n_joints = len(independent)
        self.nq = 7 + self.n_joints
        self.nv = 6 + self.n_joints
        self.mimic = dict(facts.mimic)

        # Full q = q[_q_src] * _q_mul + _q_off; full v = S v.
        q_src = np.arange(model.nq)
        q_mul = np.ones(model.nq)
        q_off = np.zeros(model.nq)
        S = np.zeros((model.nv, self.nv))
        S[:6, :6] = np.eye(6)
        for jid, jname in enumerate(full_joints, start=2):
            master, mul, off = facts.mimic.get(jname, (jname, 1.0, 0.0))
            k = self.joint_index[master]
            q_src[model.idx_qs[jid]] = 7 + k
            q_mul[model.idx_qs[jid]] = mul
            q_off[model.idx_qs[jid]] = off
            S[model.idx_vs[jid], 6 + k] = mul
        self._q_src, self._q_mul, self._q_off = q_src, q_mul, q_off
        self._has_mimic = bool(facts.mimic)
        # Mimic joints that copy their master (NAO's RHipYawPitch) need no arithmetic.
        self._mimic_affine = bool((q_mul != 1.0).any() or (q_off != 0.0).any())
        self.velocity_map = S   # (model.nv, nv): full velocity = velocity_map @ v
        self._S = S if self._has_mimic else None
        ids = [model.getJointId(j) for j in independent]
        self._q_keep = np.r_[np.arange(7), [model.idx_qs[i] for i in ids]].astype(int)
        iq = np.array([model.idx_qs[i] for i in ids])
        iv = np.array([model.idx_vs[i] for i in ids])
        self.lower_rad = np.array(model.lowerPositionLimit[iq], dtype=float)
        self.upper_rad = np.array(model.upperPositionLimit[iq], dtype=float)
        velocity = np.array(model.velocityLimit[iv], dtype=float)
        self.velocity_limit_rad_s = np.where(velocity > 0.0, velocity, np.inf)
        bad = np.flatnonzero(self.lower_rad > self.upper_rad)
        if bad.size:
            raise self._fail(f"joint {independent[bad[0]]}: lower limit above upper limit")
        self._sole_boxes = facts.sole_boxes

    def _build_canonical(self, description: RobotDescription) -> None:
        source = description.source or self.urdf_path
        for role, joint in description.roles.items():
            if joint not in self.joint_index:
                what = ("a mimic joint" if joint in self.mimic else "not a joint of the URDF")
                raise RobotModelError(f"[roles] {role} = {joint!r}: {what} (roles need "
                                      f"independent revolute joints)", path=source)
        check_roles(description.roles, source, described=description.source is not None)
        #: role -> robot joint, every role the description gives.
        self.roles = dict(description.roles)
        #: robot joint -> role.
        self.joint_roles = description.joint_roles()
        canonical = {c: (description.roles[c], 1.0, 0.0) for c in CANONICAL_JOINTS
                     if c in description.roles}
        self.canonical = canonical
        self._canonical_zero = np.zeros(self.n_joints)
        for joint, _, offset in canonical.values():
            self._canonical_zero[self.joint_index[joint]] = offset

    def _build_structure(self, model: pin.Model) -> None:
        """The limbs' chains, axes and link directions (:func:`imitate_eval.limbs.analyse`)."""
        from .limbs import analyse
        from .robot_description import ROLE_INDEX

        limits = {j: (float(lo), float(hi)) for j, lo, hi in zip(
            self.joint_names, self.lower_rad, self.upper_rad, strict=True)}
        self.structure = analyse(model, self._expand(self.configuration(self._canonical_zero)),
                                 self.roles, limits, self.description.source or self.urdf_path)
        #: Link name -> the link's direction in its own frame (the similarity's link vector).
        self.link_axes = dict(self.structure.link_axes)
        initial = self._canonical_zero.copy()
        signs = dict(zip(("HeadYaw", "HeadPitch"), self.structure.head_signs, strict=True))
        for role, joint in self.roles.items():
            initial[self.joint_index[joint]] = (self.structure.initial_roles[ROLE_INDEX[role]]
                                                * signs.get(role, 1.0))
        self._initial_angles = initial

    def _add_pipeline_frames(self, model: pin.Model, facts: _UrdfFacts) -> None:
        """Add the keypoint and link frames; all are fixed to existing joints."""
        self.sole_frames = {side: spec.frame for side, spec in self.description.soles.items()}
        for side, link in self.sole_frames.items():
            if not model.existFrame(link, pin.FrameType.BODY):
                raise RobotModelError(f"the URDF has no {link} link (the {side} sole frame; "
                                      f"[soles] in the description)",
                                      path=self.description.source or self.urdf_path)
        data = model.createData()
        q0 = self._expand(self.configuration(self._canonical_zero))
        pin.framesForwardKinematics(model, data, q0)
        structure = self.structure

        def body_frame(link: str) -> int:
            if link is None or not model.existFrame(link, pin.FrameType.BODY):
                raise self._fail(f"link {link!r} has no frame in the model")
            return model.getFrameId(link, pin.FrameType.BODY)

        # Every link frame is parallel to the body frame (x forward, y left, z up) at the zero
        # posture, as NAO's own link frames are to its torso.
        R_body = structure.body_rotation
        self.link_frames = {}
        link_frame_ids = {}
        for link_name in LINK_NAMES + MOTHER_LINK_NAMES:
            joint = self.roles[structure.link_roles[link_name]]
            parent = structure.link_is_parent.get(link_name, False)
            fid = body_frame((facts.parent_link if parent else facts.child_link)[joint])
            body = model.frames[fid]
            R_fix = data.oMf[fid].rotation.T @ R_body
            placement = body.placement * pin.SE3(R_fix, np.zeros(3))
            frame_name = f"link_{link_name}"
            link_frame_ids[link_name] = model.addFrame(
                pin.Frame(frame_name, body.parentJoint, fid, placement, pin.FrameType.OP_FRAME))
            if link_name in LINK_NAMES:
                self.link_frames[link_name] = frame_name

        def at_joint(name: str, joint: str, offset: np.ndarray) -> int:
            jid = model.getJointId(joint)
            return model.addFrame(pin.Frame(
                f"keypoint_{name}", jid, model.getFrameId(joint, pin.FrameType.JOINT),
                pin.SE3(np.eye(3), offset), pin.FrameType.OP_FRAME))

        self.keypoint_names = KEYPOINT_NAMES
        keypoint_ids = {}
        for limb in structure.limbs:
            ends = ("Shoulder", "Elbow", "Wrist") if limb.kind == "arm" else ("Hip", "Knee",
                                                                              "Ankle")
            joints = (self.roles[limb.pair[1]], self.roles[limb.bend], limb.distal_joint)
            for end, joint in zip(ends, joints, strict=True):
                keypoint_ids[f"{limb.side}{end}"] = at_joint(f"{limb.side}{end}", joint,
                                                             np.zeros(3))
        for side in ("left", "right"):
            keypoint_ids[f"{side[0].upper()}Sole"] = body_frame(self.sole_frames[side])
        above = np.array([0.0, 0.0, HEAD_POINT_ABOVE_HEAD_PITCH_M])
        head_joints = [self.roles[r] for r in structure.head if r is not None]
        head = model.frames[link_frame_ids["Head"]]
        if head_joints:
            neck_joint = min(head_joints, key=lambda j: len(_ancestors(model, j)))
            keypoint_ids["Neck"] = at_joint("Neck", neck_joint, np.zeros(3))
            last = self.roles[structure.link_roles["Head"]]
            keypoint_ids["Head"] = at_joint("Head", last, head.placement.rotation @ above)
        else:
            # A fixed head: the neck between the shoulders, on the torso.
            torso = model.frames[link_frame_ids["Torso"]]
            jid = torso.parentJoint
            oMj = data.oMi[jid]
            left, right = (data.oMi[model.getJointId(self.roles[f"{s}ShoulderRoll"])].translation
                           for s in "LR")
            shoulders = 0.5 * (left + right)
            neck = oMj.inverse() * pin.SE3(np.eye(3), shoulders)
            for name, offset in (("Neck", np.zeros(3)), ("Head", R_body @ above)):
                keypoint_ids[name] = model.addFrame(pin.Frame(
                    f"keypoint_{name}", jid, torso.parentFrame,
                    pin.SE3(np.eye(3), neck.translation + oMj.rotation.T @ offset),
                    pin.FrameType.OP_FRAME))
        self._keypoint_ids = tuple(keypoint_ids[k] for k in KEYPOINT_NAMES)
        self._link_frame_ids = tuple(link_frame_ids[k] for k in LINK_NAMES)
        self._mother_frame_ids = tuple(link_frame_ids[k] for k in MOTHER_LINK_NAMES)

    def _build_support(self, description: RobotDescription) -> None:
        """Support rectangles per polygon kind and side, in the sole frame."""
        model, data = self.model, self._batch_data
        support: dict[str, dict[str, Rectangle]] = {"fsr": {}, "sole": {}}
        pin.framesForwardKinematics(model, data, self._expand(self.configuration(
            self._canonical_zero)))
        for side, link in self.sole_frames.items():
            sole_id = model.getFrameId(link, pin.FrameType.BODY)
            sole = model.frames[sole_id]
            points = set()
            for frame in model.frames:
                if "fsr" in frame.name.lower() and frame.parentJoint == sole.parentJoint:
                    p = (sole.placement.inverse() * frame.placement).translation
                    points.add((round(float(p[0]), 9), round(float(p[1]), 9)))
            if len(points) >= 3:
                xy = np.array(sorted(points))
                support["fsr"][side] = (float(xy[:, 0].min()), float(xy[:, 0].max()),
                                        float(xy[:, 1].min()), float(xy[:, 1].max()))
            if link in self._sole_boxes:
                support["sole"][side] = self._sole_boxes[link]
        for kind, sides in description.support.items():
            support[kind].update(sides)
        for side in self.sole_frames:
            have = [k for k in ("fsr", "sole") if side in support[k]]
            if not have:
                raise self._fail(f"no support polygon for {self.sole_frames[side]}: give the "
                                 f"foot FSR frames (names containing 'fsr', fixed to the foot) "
                                 f"or a <collision><box> on the {self.sole_frames[side]} link")
            for kind in ("fsr", "sole"):
                support[kind].setdefault(side, support[have[0]][side])
        self._support = support

    # ------------------------------------------------------------------------ coordinates

    def _expand(self, q: np.ndarray) -> np.ndarray:
        """Full Pinocchio configuration (model.nq,) of an independent configuration q (nq,)."""
        q_full = q[self._q_src]
        if self._mimic_affine:
            q_full *= self._q_mul
            q_full += self._q_off
        return q_full

    def full_configuration(self, q: np.ndarray) -> np.ndarray:
        """q (nq,) -> the configuration of :attr:`model` (model.nq,), mimic joints filled in."""
        return self._expand(self._check_q(q))

    def expand_configuration(self, q: np.ndarray) -> np.ndarray:
        """:meth:`full_configuration` for inner loops: ``q`` a float64 array, whose shape alone
        is checked."""
        if q.shape != (self.nq,):
            self._check_q(q)
        return self._expand(q)

    def _check_q(self, q: np.ndarray) -> np.ndarray:
        q = np.asarray(q, dtype=float)
        if q.shape != (self.nq,):
            raise ValueError(f"{self.name}: configuration must have shape ({self.nq},), "
                             f"got {q.shape}")
        return q

    def initial_joint_angles(self) -> np.ndarray:
        """The paper's initial posture (Section 3.2): arms and legs pointing down, every twist
        0 (on NAO: ShoulderPitch = pi/2, everything else 0), in this robot's own angles
        (:mod:`imitate_eval.limbs`), clipped into the joint limits (NAO's elbow roll cannot be
        0: it stops at +-0.0349 rad). Shape (n_joints,), rad.
        """
        return np.clip(self._initial_angles, self.lower_rad, self.upper_rad)

    def canonical_to_joint_angles(self, canonical_angles: Mapping[str, float | np.ndarray],
                                  base: np.ndarray | None = None) -> np.ndarray:
        """Robot joint angles from canonical (NAO-named) angles: sign * value + offset.

        ``canonical_angles`` maps canonical names to scalars or arrays of one common shape
        ``(...)``; names this robot has no counterpart for are ignored. Joints not given keep
        ``base`` (default: the canonical zero posture). Returns ``(..., n_joints)``, not clipped.
        """
        values = {c: np.asarray(v, dtype=float) for c, v in canonical_angles.items()
                  if c in self.canonical}
        shape = np.broadcast_shapes(*(v.shape for v in values.values())) if values else ()
        start = self._canonical_zero if base is None else np.asarray(base, dtype=float)
        out = np.array(np.broadcast_to(start, shape + (self.n_joints,)), dtype=float)
        for c, value in values.items():
            joint, sign, offset = self.canonical[c]
            out[..., self.joint_index[joint]] = sign * value + offset
        return out

    def configuration(self, joint_angles: np.ndarray, base_translation: np.ndarray | None = None,
                      base_rotation: np.ndarray | None = None) -> np.ndarray:
        """q (nq,) from joint angles (n_joints,), base position (3,) m and rotation (3, 3).

        The base defaults to the world origin with the world's axes.
        """
        joint_angles = np.asarray(joint_angles, dtype=float)
        if joint_angles.shape != (self.n_joints,):
            raise ValueError(f"{self.name}: joint angles must have shape ({self.n_joints},), "
                             f"got {joint_angles.shape}")
        q = np.empty(self.nq)
        q[:3] = 0.0 if base_translation is None else np.asarray(base_translation, dtype=float)
        if base_rotation is None:
            q[3:7] = (0.0, 0.0, 0.0, 1.0)
        else:
            rotation = np.asarray(base_rotation, dtype=float)
            if rotation.shape != (3, 3):
                raise ValueError(f"base rotation must be a (3, 3) matrix, got {rotation.shape}")
            q[3:7] = pin.Quaternion(rotation).normalized().coeffs()
        q[7:] = joint_angles
        return q

    def joint_angles(self, q: np.ndarray) -> np.ndarray:
        """The joint part of q: (n_joints,), rad."""
        return np.array(self._check_q(q)[7:])

    def integrate(self, q: np.ndarray, v: np.ndarray, dt: float) -> np.ndarray:
        """q moved by the constant velocity v (nv,) for dt seconds (base on SE(3))."""
        if type(v) is not np.ndarray or v.dtype != np.float64:
            v = np.asarray(v, dtype=float)
        if v.shape != (self.nv,):
            raise ValueError(f"{self.name}: velocity must have shape ({self.nv},), got {v.shape}")
        if type(q) is not np.ndarray or q.shape != (self.nq,) or q.dtype != np.float64:
            q = self._check_q(q)
        # Every joint has one coordinate (checked at load) and integrates additively; the free
        # flyer moves by the exponential of its twist, as Pinocchio's integrate does (compiled,
        # without expanding q and v to the model's coordinates; tests compare the two).
        out = np.empty(self.nq)
        integrate_configuration(q, v, float(dt), out)
        return out

    # ----------------------------------------------------------------------------- cached

    def update(self, q: np.ndarray, frames: tuple[str, ...] | None = None,
               com: bool = True) -> None:
        """Forward kinematics, frame placements, joint Jacobians, COM and COM Jacobian at q.

        For tight loops: ``frames`` limits the frame placements to those frames (the others,
        and their :meth:`frame_pose`, then stay stale), ``com=False`` skips the COM and its
        Jacobian (:meth:`update_com` computes them later for the same q).
        """
        if q.shape != (self.nq,):
            self._check_q(q)
        model, data = self.model, self._data
        q_full = self._expand(q)
        pin.computeJointJacobians(model, data, q_full)   # also the joint placements
        if frames is None:
            pin.updateFramePlacements(model, data)
        else:
            for fid in self._frame_id_tuple(frames):
                pin.updateFramePlacement(model, data, fid)
        if com:
            pin.jacobianCenterOfMass(model, data, False)  # uses the placements just computed

    def update_com(self) -> None:
        """The COM and its Jacobian at the q of the last :meth:`update` (after ``com=False``)."""
        pin.jacobianCenterOfMass(self.model, self._data, False)

    def com(self) -> np.ndarray:
        """Whole-robot centre of mass in the world, (3,) m."""
        return self._data.com[0].copy()

    def com_jacobian(self, out: np.ndarray | None = None) -> np.ndarray:
        """d com / d v in the world, (3, nv); written into ``out`` if given."""
        if self._S is None:
            if out is None:
                return self._data.Jcom.copy()
            out[...] = self._data.Jcom
            return out
        return np.matmul(self._data.Jcom, self._S, out=out)

    def _frame_id_tuple(self, frames: tuple[str, ...]) -> tuple[int, ...]:
        ids = self._frame_id_tuples.get(frames)
        if ids is None:
            ids = self._frame_id_tuples[frames] = tuple(self._frame_id(f) for f in frames)
        return ids

    def _frame_id(self, frame: str) -> int:
        fid = self._frame_ids.get(frame)
        if fid is None:
            # A URDF link and its parent joint may share a name (NAO's LAnklePitch); both
            # frames sit at the same place, so take the first kind that matches.
            for kind in (pin.FrameType.OP_FRAME, pin.FrameType.BODY, pin.FrameType.JOINT,
                         pin.FrameType.FIXED_JOINT):
                if self.model.existFrame(frame, kind):
                    fid = self._frame_ids[frame] = self.model.getFrameId(frame, kind)
                    return fid
            raise RobotModelError(f"robot {self.name} has no frame {frame!r}")
        return fid

    def frame_pose(self, frame: str) -> tuple[np.ndarray, np.ndarray]:
        """(R (3, 3), p (3,)): the frame's orientation and origin in the world."""
        placement = self._data.oMf[self._frame_id(frame)]
        return placement.rotation.copy(), placement.translation.copy()

    def frame_placements(self, frames: tuple[str, ...],
                         out: np.ndarray | None = None) -> np.ndarray:
        """(k, 4, 4) homogeneous transforms (world from frame) of ``frames``, as one array
        (written into ``out`` if given): rotation ``[:, :3, :3]``, origin ``[:, :3, 3]``."""
        oMf = self._data.oMf
        if out is None:
            out = np.empty((len(frames), 4, 4))
        for i, fid in enumerate(self._frame_id_tuple(frames)):
            out[i] = oMf[fid].homogeneous
        return out

    def frame_jacobians(self, frames: tuple[str, ...], out: np.ndarray | None = None,
                        com: bool = False) -> np.ndarray:
        """(6 k, nv): :meth:`frame_jacobian` of each of ``frames``, stacked, then with
        ``com=True`` the 3 rows of :meth:`com_jacobian` (written into ``out`` if given; one fold
        onto the independent coordinates for all of them)."""
        model, data = self.model, self._data
        ids = self._frame_id_tuple(frames)
        rows = 6 * len(frames) + (3 if com else 0)
        if self._S is None:
            if out is None:
                out = np.empty((rows, self.nv))
            full = out
        else:
            full = self._jacobian_rows.get(rows)
            if full is None:
                full = self._jacobian_rows[rows] = np.empty((rows, model.nv))
        for i, fid in enumerate(ids):
            full[6 * i:6 * i + 6] = pin.getFrameJacobian(model, data, fid, _LOCAL_WORLD_ALIGNED)
        if com:
            full[rows - 3:] = data.Jcom
        if self._S is None:
            return out
        return np.matmul(full, self._S, out=out)

    def frame_jacobian(self, frame: str, out: np.ndarray | None = None) -> np.ndarray:
        """(6, nv): linear then angular velocity of the frame, world axes at its origin;
        written into ``out`` if given."""
        J = pin.getFrameJacobian(self.model, self._data, self._frame_id(frame),
                                 _LOCAL_WORLD_ALIGNED)
        if self._S is None:
            if out is None:
                return J
            out[...] = J
            return out
        return np.matmul(J, self._S, out=out)

    def keypoints(self) -> np.ndarray:
        """(len(keypoint_names), 3) world positions of the keypoints, m."""
        oMf = self._data.oMf
        return np.array([oMf[i].translation for i in self._keypoint_ids])

    # ------------------------------------------------------------------------------ batch

    def _batch(self, q_batch: np.ndarray, ids: tuple[int, ...], rotations: bool,
               translations: bool = False) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
        """Frame rotations ``(n, k, 3, 3)`` or translations ``(n, k, 3)``, or both (a pair)
        with ``rotations`` and ``translations``: one forward-kinematics pass per configuration."""
        q_batch = np.asarray(q_batch, dtype=float)
        if q_batch.ndim != 2 or q_batch.shape[1] != self.nq:
            raise ValueError(f"{self.name}: configurations must have shape (n, {self.nq}), "
                             f"got {q_batch.shape}")
        model, data = self.model, self._batch_data
        both = rotations and translations
        out = np.empty((len(q_batch), len(ids)) + ((3, 3) if rotations else (3,)))
        origins = np.empty((len(q_batch), len(ids), 3)) if both else out
        q_full = q_batch[:, self._q_src]
        if self._mimic_affine:
            q_full = q_full * self._q_mul + self._q_off
        # Views of the frames' placements in Pinocchio's memory (eigenpy shares it), updated in
        # place by each pass: one call for every frame costs less than a call and a returned
        # copy per frame read (the same products, the same numbers).
        views = [(data.oMf[fid].rotation, data.oMf[fid].translation) for fid in ids]
        for n, qf in enumerate(q_full):
            pin.framesForwardKinematics(model, data, qf)
            for k, (rotation, translation) in enumerate(views):
                if rotations:
                    out[n, k] = rotation
                if not rotations or both:
                    origins[n, k] = translation
        return (out, origins) if both else out

    def keypoints_batch(self, q_batch: np.ndarray) -> np.ndarray:
        """(n, nq) configurations -> (n, len(keypoint_names), 3) world keypoints, m."""
        return self._batch(q_batch, self._keypoint_ids, rotations=False)

    def link_rotations_batch(self, q_batch: np.ndarray,
                             mothers: bool = False) -> dict[str, np.ndarray]:
        """(n, nq) configurations -> link name (:data:`LINK_NAMES`, with ``mothers`` also
        :data:`MOTHER_LINK_NAMES`) -> (n, 3, 3) rotation of its frame to the world."""
        names = LINK_NAMES + (MOTHER_LINK_NAMES if mothers else ())
        ids = self._link_frame_ids + (self._mother_frame_ids if mothers else ())
        rotations = self._batch(q_batch, ids, rotations=True)
        return {link: rotations[:, k] for k, link in enumerate(names)}

    def link_rotations_and_sole_poses_batch(
            self, q_batch: np.ndarray) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
        """:meth:`link_rotations_batch` and the sole frames' poses from one forward-kinematics
        pass per configuration (the similarity evaluation needs both): link rotations, then the
        left and right soles' rotations ``(n, 2, 3, 3)`` and origins ``(n, 2, 3)``, world."""
        soles = tuple(self.model.getFrameId(self.sole_frames[side]) for side in ("left", "right"))
        rotations, origins = self._batch(
            q_batch, self._link_frame_ids + self._mother_frame_ids + soles, rotations=True,
            translations=True)
        names = LINK_NAMES + MOTHER_LINK_NAMES
        n_links = len(names)
        links = {link: rotations[:, k] for k, link in enumerate(names)}
        return links, rotations[:, n_links:], origins[:, n_links:]

    # ------------------------------------------------------------------------------- misc

    def support_rectangle(self, side: str, polygon: str = "fsr") -> Rectangle:
        """(x_min, x_max, y_min, y_max) of one foot's support rectangle in its sole frame, m.

        ``polygon``: "fsr" (inside the force sensors, facts sheet §3.3 option A for NAO) or
        "sole" (the sole outline, option C).
        """
        if side not in self.sole_frames:
            raise ValueError(f"side must be 'left' or 'right', got {side!r}")
        if polygon not in self._support:
            raise ValueError(f"polygon must be 'fsr' or 'sole', got {polygon!r}")
        return self._support[polygon][side]

    def total_mass(self) -> float:
        """Sum of all link masses, kg."""
        return float(pin.computeTotalMass(self.model))
