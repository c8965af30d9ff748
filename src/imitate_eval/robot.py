"""Robot models on Pinocchio: NAO H25 V5 built in, Romeo from example-robot-data, or a URDF.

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
import importlib.metadata
import importlib.resources
import os
import sys
import tempfile
import xml.etree.ElementTree as ET
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pinocchio as pin

from .errors import RobotModelError
from .mapping import CANONICAL_JOINTS
from .qp_kernels import integrate_configuration

PRESETS = ("nao", "romeo")

_LOCAL_WORLD_ALIGNED = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED

# CANONICAL_JOINTS (imported above): the joint names GA-LVVJ produces, NAO's names and signs.

KEYPOINT_NAMES = ("LShoulder", "LElbow", "LWrist", "RShoulder", "RElbow", "RWrist",
                  "LHip", "LKnee", "LAnkle", "RHip", "RKnee", "RAnkle",
                  "Neck", "Head", "LSole", "RSole")

LINK_NAMES = ("Torso", "LUpperArm", "LLowerArm", "LThigh", "LTibia",
              "RUpperArm", "RLowerArm", "RThigh", "RTibia", "Head")

#: The Head keypoint sits this far above the HeadPitch joint along the head's z axis (m).
HEAD_POINT_ABOVE_HEAD_PITCH_M = 0.08

# Keypoint -> canonical joint whose centre it is (None: the sole frame of that side).
# NAO's ElbowYaw/ElbowRoll, WristYaw and the three hip joints each share one centre.
_KEYPOINT_JOINTS = {
    "LShoulder": "LShoulderPitch", "LElbow": "LElbowRoll", "LWrist": "LWristYaw",
    "RShoulder": "RShoulderPitch", "RElbow": "RElbowRoll", "RWrist": "RWristYaw",
    "LHip": "LHipPitch", "LKnee": "LKneePitch", "LAnkle": "LAnklePitch",
    "RHip": "RHipPitch", "RKnee": "RKneePitch", "RAnkle": "RAnklePitch",
    "Neck": "HeadYaw", "Head": "HeadPitch", "LSole": None, "RSole": None,
}

# Link -> the canonical joint that moves it (the link is that joint's child). The torso is the
# parent link of the shoulders.
_LINK_JOINTS = {
    "LUpperArm": "LShoulderRoll", "LLowerArm": "LElbowRoll", "LThigh": "LHipPitch",
    "LTibia": "LKneePitch", "RUpperArm": "RShoulderRoll", "RLowerArm": "RElbowRoll",
    "RThigh": "RHipPitch", "RTibia": "RKneePitch", "Head": "HeadPitch",
}
_TORSO_CHILD_JOINT = "LShoulderPitch"

_REQUIRED_CANONICAL = tuple(sorted({j for j in _KEYPOINT_JOINTS.values() if j}
                                   | set(_LINK_JOINTS.values()) | {_TORSO_CHILD_JOINT}))

_SOLE_LINKS = {"left": "l_sole", "right": "r_sole"}

Rectangle = tuple[float, float, float, float]


@dataclass(frozen=True)
class _Preset:
    """What a preset adds to its URDF: joint correspondence and support rectangles."""

    canonical: dict[str, tuple[str, float, float]] | None = None  # None: identity by name
    support: dict[str, dict[str, Rectangle]] = field(default_factory=dict)


# NAO support rectangles in the sole frame (x toe > 0, y left > 0), facts sheet §3.3:
# "fsr" = option A, the axis-aligned rectangle inside the four FSRs (Aldebaran FSR page);
# "sole" = option C, the sole outline (B-Human's measured RobotDimensions).
_NAO = _Preset(support={
    "fsr": {"left": (-0.02965, 0.07025, -0.0191, 0.0299),
            "right": (-0.02965, 0.07025, -0.0299, 0.0191)},
    "sole": {"left": (-0.050, 0.110, -0.03878, 0.05002),
             "right": (-0.050, 0.110, -0.05002, 0.03878)},
})

# Romeo (example-robot-data romeo.urdf, zero posture: arms forward, legs straight, like NAO).
# Its joints named after the motion they make in the arm's own frame differ from NAO's names:
# Romeo's ShoulderYaw (about z) is NAO's ShoulderRoll, its ElbowRoll (about the upper-arm x axis)
# is NAO's ElbowYaw, its ElbowYaw (about z) is NAO's ElbowRoll, its WristRoll (about the forearm)
# is NAO's WristYaw. Every axis points the same way as NAO's at the zero posture and the ranges
# have NAO's signs (e.g. LElbowYaw -1.57..0 bends like NAO's LElbowRoll), so all signs are +1.
# Only the shoulder differs: at the zero posture Romeo's ShoulderPitch axis is 26.5 deg and its
# ShoulderYaw axis 10 deg away from NAO's (tilted URDF origins), so ShoulderPitch = pi/2 points
# Romeo's upper arm about 11 deg off straight down: the arm correspondence is approximate.
# Romeo's HipYaw is a pure yaw with no NAO counterpart (NAO's HipYawPitch turns about a 45 deg
# axis), so LHipYawPitch is not mapped; Romeo's TrunkYaw, HeadPitch, HeadRoll, WristYaw and
# WristPitch have no NAO counterpart either and stay where the caller puts them.
# The head: NAO's HeadPitch sits at the neck, like Romeo's NeckPitch, hence that choice.
_ROMEO_CANONICAL = {
    "HeadYaw": ("NeckYaw", 1.0, 0.0), "HeadPitch": ("NeckPitch", 1.0, 0.0),
    **{f"{s}{c}": (f"{s}{r}", 1.0, 0.0) for s in "LR" for c, r in (
        ("ShoulderPitch", "ShoulderPitch"), ("ShoulderRoll", "ShoulderYaw"),
        ("ElbowYaw", "ElbowRoll"), ("ElbowRoll", "ElbowYaw"), ("WristYaw", "WristRoll"),
        ("Hand", "Hand"), ("HipRoll", "HipRoll"), ("HipPitch", "HipPitch"),
        ("KneePitch", "KneePitch"), ("AnklePitch", "AnklePitch"),
        ("AnkleRoll", "AnkleRoll"))},
}
# Romeo's sole: the bounding box of the collision-mesh vertices (LAnkleRoll.dae) lying within
# 2 mm of the sole plane, in the sole frame (which is 0.0684 m straight below the ankle).
# Romeo's URDF has only four FSR frames per foot (two at the toe, one at the heel centre, one in
# the middle), which outline no usable rectangle; "fsr" is therefore this sole rectangle shrunk
# by 10 mm on every side (a documented guess).
_ROMEO = _Preset(canonical=_ROMEO_CANONICAL, support={
    "sole": {"left": (-0.0735, 0.1172, -0.0488, 0.0618),
             "right": (-0.0735, 0.1172, -0.0618, 0.0488)},
    "fsr": {"left": (-0.0635, 0.1072, -0.0388, 0.0518),
            "right": (-0.0635, 0.1072, -0.0518, 0.0388)},
})


def _preset_error(what: str) -> RobotModelError:
    return RobotModelError(f"{what}; --robot takes a preset ({', '.join(PRESETS)}) or the path "
                           f"of a URDF file whose joints use Aldebaran names")


def _nao_urdf() -> tuple[Path, str]:
    resource = importlib.resources.files("imitate_eval.robots") / "nao_h25_v5.urdf"
    return Path(str(resource)), resource.read_text(encoding="utf-8")


def _romeo_urdf() -> tuple[Path, str]:
    suffix = "romeo_description/urdf/romeo.urdf"
    try:
        dist = importlib.metadata.distribution("example-robot-data")
    except importlib.metadata.PackageNotFoundError:
        raise RobotModelError("robot preset 'romeo' needs the example-robot-data package "
                              "(pip install example-robot-data)") from None
    for entry in dist.files or ():
        if str(entry).replace("\\", "/").endswith(suffix):
            path = Path(str(dist.locate_file(entry)))
            try:
                return path, path.read_text(encoding="utf-8")
            except OSError as exc:
                raise RobotModelError(f"cannot read the Romeo URDF: {exc}", path=path) from None
    raise RobotModelError(f"example-robot-data {dist.version} has no {suffix}")


def load_robot(name_or_path: str | Path) -> Robot:
    """The robot of a preset name ("nao", "romeo") or of a URDF file.

    A URDF must name its joints as Aldebaran does (the canonical names of
    :data:`CANONICAL_JOINTS` that it has are mapped one to one) and have ``l_sole`` and
    ``r_sole`` links; see ``docs/robots.md``. Raises :class:`RobotModelError` if the name is not
    a preset and not a readable URDF, or if the URDF lacks what the pipeline needs.
    """
    text = str(name_or_path)
    key = text.strip().lower()
    if not isinstance(name_or_path, Path) and key in PRESETS:
        if key == "nao":
            path, xml = _nao_urdf()
            return Robot("nao", path, xml, _NAO)
        path, xml = _romeo_urdf()
        return Robot("romeo", path, xml, _ROMEO)
    path = Path(name_or_path)
    if not path.is_file():
        raise _preset_error(f"unknown robot {text!r} (not a preset and no such file)")
    try:
        xml = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise RobotModelError(f"cannot read the URDF: {exc}", path=path) from None
    return Robot(path.stem, path, xml, _Preset())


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


def _read_urdf_facts(xml: str, path: Path) -> _UrdfFacts:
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
            if link.get("name") not in _SOLE_LINKS.values():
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
    return _UrdfFacts(mimic, parent_link, child_link, sole_boxes)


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

    def __init__(self, name: str, urdf_path: Path, xml: str, preset: _Preset) -> None:
        self.name = name
        self.urdf_path = Path(urdf_path)
        facts = _read_urdf_facts(xml, self.urdf_path)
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
        self._build_canonical(preset)
        self._add_pipeline_frames(model, facts)
        self.model = model
        self._data = model.createData()
        self._batch_data = model.createData()
        self._frame_ids: dict[str, int] = {}
        self._jacobian_rows: dict[int, np.ndarray] = {}
        self._frame_id_tuples: dict[tuple[str, ...], tuple[int, ...]] = {}
        self._build_support(preset)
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

    def _build_canonical(self, preset: _Preset) -> None:
        if preset.canonical is None:
            canonical = {c: (c, 1.0, 0.0) for c in CANONICAL_JOINTS if c in self.joint_index}
        else:
            canonical = dict(preset.canonical)
        for c, (joint, _, _) in canonical.items():
            if joint not in self.joint_index:
                raise self._fail(f"canonical joint {c} maps to {joint!r}, which is not an "
                                 f"independent joint of the model")
        missing = [c for c in _REQUIRED_CANONICAL if c not in canonical]
        if missing:
            raise self._fail(f"the URDF lacks the joints {', '.join(missing)} (Aldebaran names "
                             f"are required for the keypoints and link frames)")
        self.canonical = canonical
        self._canonical_zero = np.zeros(self.n_joints)
        for joint, _, offset in canonical.values():
            self._canonical_zero[self.joint_index[joint]] = offset

    def _add_pipeline_frames(self, model: pin.Model, facts: _UrdfFacts) -> None:
        """Add the keypoint and link frames; all are fixed to existing joints."""
        for side, link in _SOLE_LINKS.items():
            if not model.existFrame(link, pin.FrameType.BODY):
                raise self._fail(f"the URDF has no {link} link (the {side} sole frame)")
        self.sole_frames = dict(_SOLE_LINKS)
        data = model.createData()
        q0 = self._expand(self.configuration(self._canonical_zero))
        pin.framesForwardKinematics(model, data, q0)

        def body_frame(link: str) -> int:
            if link is None or not model.existFrame(link, pin.FrameType.BODY):
                raise self._fail(f"link {link!r} has no frame in the model")
            return model.getFrameId(link, pin.FrameType.BODY)

        torso_link = facts.parent_link[self.canonical[_TORSO_CHILD_JOINT][0]]
        R_torso = data.oMf[body_frame(torso_link)].rotation.copy()
        links = {"Torso": torso_link}
        links.update({k: facts.child_link[self.canonical[c][0]] for k, c in _LINK_JOINTS.items()})

        self.link_frames = {}
        link_frame_ids = {}
        for link_name in LINK_NAMES:
            fid = body_frame(links[link_name])
            body = model.frames[fid]
            # Rotate so that the frame is parallel to the torso at the canonical zero posture.
            R_fix = data.oMf[fid].rotation.T @ R_torso
            placement = body.placement * pin.SE3(R_fix, np.zeros(3))
            frame_name = f"link_{link_name}"
            link_frame_ids[link_name] = model.addFrame(
                pin.Frame(frame_name, body.parentJoint, fid, placement, pin.FrameType.OP_FRAME))
            self.link_frames[link_name] = frame_name

        self.keypoint_names = KEYPOINT_NAMES
        keypoint_ids = []
        for kp in KEYPOINT_NAMES:
            joint = _KEYPOINT_JOINTS[kp]
            if joint is None:
                side = "left" if kp[0] == "L" else "right"
                keypoint_ids.append(body_frame(_SOLE_LINKS[side]))
                continue
            jid = model.getJointId(self.canonical[joint][0])
            offset = np.zeros(3)
            if kp == "Head":
                head = model.frames[link_frame_ids["Head"]]
                offset = head.placement.rotation @ np.array(
                    [0.0, 0.0, HEAD_POINT_ABOVE_HEAD_PITCH_M])
            joint_frame = model.getFrameId(self.canonical[joint][0], pin.FrameType.JOINT)
            keypoint_ids.append(model.addFrame(pin.Frame(
                f"keypoint_{kp}", jid, joint_frame, pin.SE3(np.eye(3), offset),
                pin.FrameType.OP_FRAME)))
        self._keypoint_ids = tuple(keypoint_ids)
        self._link_frame_ids = tuple(link_frame_ids[k] for k in LINK_NAMES)

    def _build_support(self, preset: _Preset) -> None:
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
        for kind, sides in preset.support.items():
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
        """The paper's initial posture (Section 3.2): ShoulderPitch = pi/2, everything else 0.

        In canonical angles, mapped to this robot, then clipped into the joint limits (NAO's
        elbow roll cannot be 0: it stops at +-0.0349 rad). Shape (n_joints,), rad.
        """
        values = {c: 0.0 for c in self.canonical}
        for c in ("LShoulderPitch", "RShoulderPitch"):
            if c in values:
                values[c] = np.pi / 2
        return np.clip(self.canonical_to_joint_angles(values), self.lower_rad, self.upper_rad)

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

    def link_rotations_batch(self, q_batch: np.ndarray) -> dict[str, np.ndarray]:
        """(n, nq) configurations -> link name -> (n, 3, 3) rotation of its frame to the world."""
        rotations = self._batch(q_batch, self._link_frame_ids, rotations=True)
        return {link: rotations[:, k] for k, link in enumerate(LINK_NAMES)}

    def link_rotations_and_sole_poses_batch(
            self, q_batch: np.ndarray) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
        """:meth:`link_rotations_batch` and the sole frames' poses from one forward-kinematics
        pass per configuration (the similarity evaluation needs both): link rotations, then the
        left and right soles' rotations ``(n, 2, 3, 3)`` and origins ``(n, 2, 3)``, world."""
        soles = tuple(self.model.getFrameId(self.sole_frames[side]) for side in ("left", "right"))
        rotations, origins = self._batch(q_batch, self._link_frame_ids + soles, rotations=True,
                                         translations=True)
        n_links = len(LINK_NAMES)
        links = {link: rotations[:, k] for k, link in enumerate(LINK_NAMES)}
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
