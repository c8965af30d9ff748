"""Similarity of the robot's and the human's postures: the WBF and LLF indices (paper Section 6).

Both indices average, over ten links (upper arms, lower arms, thighs, tibias, torso, head; the
feet are left out, Section 6.1), the correlation coefficient of eq. (42), the cosine of the angle
between a robot link vector and the corresponding human link vector:

* WBF, whole-body focused (eqs. 43-44): the robot's base frame is made to coincide with the
  human's and the links are compared in that common frame, with the ground as the reference.
* LLF, local-link focused (eqs. 45-46): each link vector is expressed in the frame of its own
  mother link (upper arm in its upper-torso frame, lower arm in the upper-arm frame, thigh in its
  lower-torso frame, tibia in the thigh frame, head in the upper torso; the torso's mother is the
  base frame), on each side separately, and compared there. A deviation of a mother link thus
  lowers the WBF of all its children but not their LLF (Section 6.2, 7.1.4).

Link vectors.
    Human (Kinect camera space): upper arm Shoulder->Elbow (V5-6), lower arm Elbow->Wrist (V6-7),
    thigh Hip->Knee (V17-18), tibia Knee->Ankle (V18-19), torso SpineBase->SpineShoulder
    (V0-1 + V1-2, the paper's two torso links), head Neck->Head (V3-4).
    Robot (world): the long axis of each link from forward kinematics, i.e. the direction that
    the link frame's axis points in: at the Aldebaran zero posture (every link frame parallel to
    the torso; facts sheet §0) the arms point forward (+x) and the legs down (-z), the torso and
    head up (+z). The axis is used rather than the joint-centre keypoints because NAO's elbow
    sits 15 mm beside the upper arm's axis (ElbowOffsetY, facts sheet §1.2): the keypoint vector
    would be 8 degrees off the direction that GA-LVVJ maps the human upper arm onto.

Frames.
    Human base frame (Section 3.5): x forward, y left, z up; z is the camera's vertical (+y, the
    paper's horizontal plane is the Kinect x-z plane), y the horizontal projection of
    HipRight->HipLeft (the body-rotation reference V17-21 of 3.5.1, reversed because our y points
    left), origin on the ground between the feet (midpoint of the ankles, at the height of the
    lowest foot or ankle point). Robot base frame: origin between the soles on the ground, x the
    mean heading of the two feet (like NAO's FRAME_ROBOT), z the world vertical.
    Human mother frames are GA-LVVJ's own (``mapping.galvvj_angles``); robot mother frames are
    the link frames of Pinocchio's forward kinematics. Both follow the same convention (parallel
    to the torso frame when the robot's joint angles are zero), so no offset is needed.

Missing data.
    A link whose vector or mother frame is missing (an untracked point, NaN, or a zero-length
    vector) has a NaN coefficient for that frame; the indices then average the links that are
    present, and are NaN only when no link can be compared. A frame whose hips are missing keeps
    the last well-defined human base frame (the first one before any), as GA-LVVJ keeps the last
    well-defined angle.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from .skeleton import JOINT_INDEX

#: The ten links of eqs. (44) and (46), in the column order of every per-link array.
LINKS: tuple[str, ...] = ("LUpperArm", "RUpperArm", "LLowerArm", "RLowerArm", "LThigh",
                          "RThigh", "LTibia", "RTibia", "Torso", "Head")
N_LINKS = len(LINKS)

_SIDES = (("L", "Left"), ("R", "Right"))


def _per_side(template: Mapping[str, tuple[str, str]]) -> dict[str, tuple[str, str]]:
    """Expand ``{"UpperArm": ("Shoulder", "Elbow")}`` into both sides' Kinect joint names."""
    return {f"{s}{link}": (f"{a}{side}", f"{b}{side}")
            for s, side in _SIDES for link, (a, b) in template.items()}


#: Link -> (from, to) Kinect joints of the human link vector (paper point numbers in the docs).
HUMAN_LINK_POINTS: dict[str, tuple[str, str]] = {
    **_per_side({"UpperArm": ("Shoulder", "Elbow"), "LowerArm": ("Elbow", "Wrist"),
                 "Thigh": ("Hip", "Knee"), "Tibia": ("Knee", "Ankle")}),
    "Torso": ("SpineBase", "SpineShoulder"),
    "Head": ("Neck", "Head"),
}

# Robot link -> (axis column, sign): the link's long axis in its own frame (Aldebaran zero
# posture: arms forward, legs down, torso and head up).
_ROBOT_LINK_AXIS: dict[str, tuple[int, float]] = {
    **{f"{s}{link}": axis for s, _ in _SIDES for link, axis in (
        ("UpperArm", (0, 1.0)), ("LowerArm", (0, 1.0)), ("Thigh", (2, -1.0)),
        ("Tibia", (2, -1.0)))},
    "Torso": (2, 1.0), "Head": (2, 1.0),
}

#: The frame each link is expressed in for the LLF (eqs. 45-46); "base" is the base frame.
MOTHER_LINK: dict[str, str] = {
    **{f"{s}{link}": mother for s, _ in _SIDES for link, mother in (
        ("UpperArm", "Torso"), ("LowerArm", f"{s}UpperArm"), ("Thigh", "Torso"),
        ("Tibia", f"{s}Thigh"))},
    "Torso": "base", "Head": "Torso",
}
#: The robot's: a thigh's mother is the pelvis (the torso's link frame where the robot has no
#: waist, as NAO; the lower torso's rotation where it has one).
ROBOT_MOTHER_LINK: dict[str, str] = {
    **MOTHER_LINK, **{f"{s}Thigh": "Pelvis" for s, _ in _SIDES}}

# A vector shorter than this (two coincident points) has no direction, m.
_MIN_NORM = 1e-9

_UP_CAMERA = np.array([0.0, 1.0, 0.0])   # Kinect camera space: +y up
_UP_WORLD = np.array([0.0, 0.0, 1.0])    # robot world: +z up


# --------------------------------------------------------------------------------------------
# The indices
# --------------------------------------------------------------------------------------------

def correlation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Eq. (42): the cosine of the angle between corresponding vectors.

    Args:
        a, b: ``(..., 3)`` vectors in one common frame (any length unit).

    Returns:
        ``(...)`` in [-1, 1]; NaN where either vector is missing (non-finite) or shorter than
        1e-9 (no direction). Identical vectors give exactly 1.
    """
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    ab = np.einsum("...i,...i->...", a, b)
    aa = np.einsum("...i,...i->...", a, a)
    bb = np.einsum("...i,...i->...", b, b)
    present = np.isfinite(ab) & (aa > _MIN_NORM**2) & (bb > _MIN_NORM**2)
    with np.errstate(invalid="ignore", divide="ignore"):
        # sqrt(aa * bb) rather than |a| |b|: for a == b it is exactly ab, so the result is 1.0.
        cosine = ab / np.sqrt(aa * bb)
    return np.where(present, np.clip(cosine, -1.0, 1.0), np.nan)


def _stack_links(vectors: Mapping[str, np.ndarray] | np.ndarray, what: str) -> np.ndarray:
    """Link -> (n, 3) mapping (or an (n, 10, 3) array in LINKS order) -> (n, 10, 3)."""
    if isinstance(vectors, Mapping):
        missing = [link for link in LINKS if link not in vectors]
        if missing:
            raise ValueError(f"{what}: no vectors for the links {', '.join(missing)}")
        stacked = np.stack([np.asarray(vectors[link], dtype=float) for link in LINKS], axis=1)
    else:
        stacked = np.asarray(vectors, dtype=float)
    if stacked.ndim != 3 or stacked.shape[1:] != (N_LINKS, 3):
        raise ValueError(f"{what}: expected (n, {N_LINKS}, 3) link vectors, got {stacked.shape}")
    return stacked


def _index(human: Mapping[str, np.ndarray] | np.ndarray,
           robot: Mapping[str, np.ndarray] | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    h = _stack_links(human, "human")
    r = _stack_links(robot, "robot")
    if h.shape != r.shape:
        raise ValueError(f"human and robot link vectors differ in shape: {h.shape} vs {r.shape}")
    per_link = correlation(h, r)
    present = np.isfinite(per_link)
    count = present.sum(axis=1)
    total = np.where(present, per_link, 0.0).sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        index = np.where(count > 0, total / count, np.nan)
    return index, per_link


def wbf(human_vectors_base: Mapping[str, np.ndarray] | np.ndarray,
        robot_vectors_base: Mapping[str, np.ndarray] | np.ndarray
        ) -> tuple[np.ndarray, np.ndarray]:
    """Eqs. (43)-(44): the WBF index from link vectors already in the common base frame.

    Args:
        human_vectors_base, robot_vectors_base: link name -> ``(n, 3)`` vector in the human's /
            robot's base frame (which are made to coincide), or ``(n, 10, 3)`` in LINKS order.

    Returns:
        ``(index (n,), per_link (n, 10))``: R_W per frame and r_w per link (LINKS order). The
        index averages the links present in that frame (NaN only if none is).
    """
    return _index(human_vectors_base, robot_vectors_base)


def llf(human_local: Mapping[str, np.ndarray] | np.ndarray,
        robot_local: Mapping[str, np.ndarray] | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eqs. (45)-(46): the LLF index from link vectors each in its mother link's frame.

    Args:
        human_local, robot_local: link name -> ``(n, 3)`` vector in the frame of its mother link
            (:data:`MOTHER_LINK`; the two mother frames are made to coincide), or
            ``(n, 10, 3)`` in LINKS order. See :func:`human_local_vectors`,
            :func:`robot_local_vectors`.

    Returns:
        ``(index (n,), per_link (n, 10))`` as :func:`wbf`.
    """
    return _index(human_local, robot_local)


# --------------------------------------------------------------------------------------------
# Frames and vectors
# --------------------------------------------------------------------------------------------

def _unit(v: np.ndarray) -> np.ndarray:
    """Rows scaled to unit length; NaN where a row is shorter than _MIN_NORM."""
    norm = np.linalg.norm(v, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(norm > _MIN_NORM, v / norm, np.nan)


def _in_frame(rotation: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """``R^T v`` per frame: (n, 3, 3) frame axes as columns, (n, 3) vectors -> (n, 3)."""
    return np.einsum("nji,nj->ni", rotation, vectors)


def _hold_last_valid(values: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Replace invalid frames by the last valid one before them (by the first valid one when
    none precedes them); unchanged when no frame is valid."""
    if valid.all() or not valid.any():
        return values
    index = np.where(valid, np.arange(len(valid)), 0)
    index = np.maximum.accumulate(index)
    first = int(np.argmax(valid))
    index[:first] = first
    return values[index]


def _points(points_m: np.ndarray) -> np.ndarray:
    points_m = np.asarray(points_m, dtype=float)
    if points_m.ndim != 3 or points_m.shape[1:] != (len(JOINT_INDEX), 3):
        raise ValueError(f"points must have shape (n, {len(JOINT_INDEX)}, 3), got "
                         f"{points_m.shape}")
    return points_m


def _joint(points_m: np.ndarray, name: str) -> np.ndarray:
    return points_m[:, JOINT_INDEX[name]]


def human_link_vectors(points_m: np.ndarray) -> dict[str, np.ndarray]:
    """The ten human link vectors (:data:`HUMAN_LINK_POINTS`).

    Args:
        points_m: ``(n, 25, 3)`` Kinect camera-space points, m, SDK joint order; NaN = missing.

    Returns:
        link -> ``(n, 3)`` vector in camera coordinates, m (NaN where a point is missing).
    """
    points_m = _points(points_m)
    return {link: _joint(points_m, b) - _joint(points_m, a)
            for link, (a, b) in HUMAN_LINK_POINTS.items()}


def _frame_from_left(left: np.ndarray, up: np.ndarray) -> np.ndarray:
    """(n, 3, 3) frames x forward, y left, z = up from a (n, 3) leftward vector (any height)."""
    horizontal = left - np.einsum("ni,i->n", left, up)[:, None] * up
    y = _unit(horizontal)
    z = np.where(np.isfinite(y).all(axis=1, keepdims=True), up, np.nan)   # NaN frame as a whole
    x = np.cross(y, z)
    return np.stack([x, y, z], axis=-1)


def human_base_frame(points_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The human base frame (paper Section 3.5) in camera coordinates.

    Args:
        points_m: ``(n, 25, 3)`` Kinect camera-space points, m.

    Returns:
        ``(R (n, 3, 3), origin_m (n, 3))``: columns of R are the axes x forward, y left, z up
        (camera +y); y is the horizontal projection of HipRight->HipLeft; the origin is on the
        ground between the feet (midpoint of the ankles at the height of the lowest foot or ankle
        point). Frames with missing hips (or ankles, for the origin) keep the last well-defined
        value; NaN only when no frame of the session has them.
    """
    points_m = _points(points_m)
    left = _joint(points_m, "HipLeft") - _joint(points_m, "HipRight")
    R = _frame_from_left(left, _UP_CAMERA)
    R = _hold_last_valid(R, np.isfinite(R).all(axis=(1, 2)))

    ankles = np.stack([_joint(points_m, "AnkleLeft"), _joint(points_m, "AnkleRight")], axis=1)
    feet = np.stack([_joint(points_m, n) for n in ("FootLeft", "FootRight", "AnkleLeft",
                                                    "AnkleRight")], axis=1)
    heights = feet @ _UP_CAMERA
    has_height = np.isfinite(heights).any(axis=1)
    ground = np.min(np.where(np.isfinite(heights), heights, np.inf), axis=1)
    ground = np.where(has_height, ground, np.nan)
    middle = ankles.mean(axis=1)
    origin = middle + (ground - middle @ _UP_CAMERA)[:, None] * _UP_CAMERA
    origin = _hold_last_valid(origin, np.isfinite(origin).all(axis=1))
    return R, origin


def _sole_poses(robot, q_batch: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(n, 2, 3, 3) rotations and (n, 2, 3) origins of the left and right sole frames, world."""
    q_batch = _configurations(robot, q_batch)
    model = robot.model
    data = model.createData()
    ids = [model.getFrameId(robot.sole_frames[side]) for side in ("left", "right")]
    rotations = np.empty((len(q_batch), 2, 3, 3))
    origins = np.empty((len(q_batch), 2, 3))
    for n, q in enumerate(q_batch):
        pin.forwardKinematics(model, data, robot.full_configuration(q))
        for k, fid in enumerate(ids):
            placement = pin.updateFramePlacement(model, data, fid)
            rotations[n, k] = placement.rotation
            origins[n, k] = placement.translation
    return rotations, origins


def _configurations(robot, q_batch: np.ndarray) -> np.ndarray:
    q_batch = np.asarray(q_batch, dtype=float)
    if q_batch.ndim != 2 or q_batch.shape[1] != robot.nq:
        raise ValueError(f"robot configurations must have shape (n, {robot.nq}), got "
                         f"{q_batch.shape}")
    return q_batch


def robot_base_frame(robot, q_batch: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The robot base frame: between the soles on the ground, heading from the feet.

    Args:
        robot: a :class:`~imitate_eval.robot.Robot`.
        q_batch: ``(n, nq)`` configurations in the world frame (z up).

    Returns:
        ``(R (n, 3, 3), origin_m (n, 3))`` in world coordinates: x the mean of the two feet's
        horizontal forward directions, y left, z the world vertical; origin the midpoint of the
        sole frames' origins, at the height of the lower sole.
    """
    return _base_frame_from_soles(*_sole_poses(robot, q_batch))


def _base_frame_from_soles(rotations: np.ndarray, origins: np.ndarray
                           ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`robot_base_frame` from the soles' rotations (n, 2, 3, 3) and origins (n, 2, 3)."""
    forward = rotations[:, :, :, 0].copy()
    forward[:, :, 2] = 0.0
    heading = _unit(_unit(forward).sum(axis=1))
    left = np.cross(_UP_WORLD, heading)
    R = _frame_from_left(left, _UP_WORLD)
    origin = origins.mean(axis=1)
    origin[:, 2] = origins[:, :, 2].min(axis=1)
    return R, origin


def _robot_vectors(rotations: Mapping[str, np.ndarray],
                   axes: Mapping[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
    """Each link's direction in the world: ``axes`` (``Robot.link_axes``: its direction in its
    own frame, from the robot's zero posture), default NAO's (arms +x, legs -z)."""
    if axes is None:
        return {link: sign * rotations[link][:, :, axis]
                for link, (axis, sign) in _ROBOT_LINK_AXIS.items()}
    return {link: np.einsum("nij,j->ni", rotations[link], axes[link]) for link in LINKS}


def robot_link_vectors(robot, q_batch: np.ndarray) -> dict[str, np.ndarray]:
    """The ten robot link vectors: each link's long axis from forward kinematics.

    Args:
        robot: a :class:`~imitate_eval.robot.Robot` (``link_rotations_batch``).
        q_batch: ``(n, nq)`` configurations.

    Returns:
        link -> ``(n, 3)`` unit vector in world coordinates.
    """
    return _robot_vectors(robot.link_rotations_batch(_configurations(robot, q_batch)),
                          getattr(robot, "link_axes", None))


def _local(vectors: Mapping[str, np.ndarray], mothers: Mapping[str, np.ndarray],
           mother_of: Mapping[str, str] = MOTHER_LINK) -> dict[str, np.ndarray]:
    return {link: _in_frame(mothers[mother_of[link]], vectors[link]) for link in LINKS}


def _robot_mothers(rotations: Mapping[str, np.ndarray]) -> Mapping[str, str]:
    return ROBOT_MOTHER_LINK if "Pelvis" in rotations else MOTHER_LINK


def robot_local_vectors(robot, q_batch: np.ndarray,
                        base_rotation: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Robot link vectors each in its mother link's frame (:data:`MOTHER_LINK`), for the LLF.

    Args:
        robot: a :class:`~imitate_eval.robot.Robot`.
        q_batch: ``(n, nq)`` configurations.
        base_rotation: ``(n, 3, 3)`` robot base frames (default :func:`robot_base_frame`).

    Returns:
        link -> ``(n, 3)`` unit vector in the mother link's frame.
    """
    q_batch = _configurations(robot, q_batch)
    rotations = robot.link_rotations_batch(q_batch, mothers=True)
    if base_rotation is None:
        base_rotation = robot_base_frame(robot, q_batch)[0]
    return _local(_robot_vectors(rotations, getattr(robot, "link_axes", None)),
                  {**rotations, "base": base_rotation}, _robot_mothers(rotations))


# Human mother link -> key of its frame in ``mapping.galvvj_angles(...).frames``.
_HUMAN_FRAME_KEY: dict[str, str] = {
    **{f"{s}{link}": f"{side.lower()}_{key}" for s, side in _SIDES for link, key in (
        ("UpperArm", "upper"), ("LowerArm", "upper_arm"), ("Thigh", "lower"),
        ("Tibia", "thigh"))},
    "Head": "head",
}


def _human_mother_frames(points_m: np.ndarray, rules=None, robot=None) -> dict[str, np.ndarray]:
    """Link -> (n, 3, 3) GA-LVVJ frame of its mother link (all links but the torso), built with
    the mapping's ``rules`` (:class:`~imitate_eval.mapping.AngleRules`, default its defaults)
    on ``robot``'s own axes (default NAO's)."""
    from .mapping import galvvj_angles

    frames = galvvj_angles(points_m, torso="segmented", rules=rules, robot=robot).frames
    return {link: frames[key] for link, key in _HUMAN_FRAME_KEY.items()}


def human_local_vectors(points_m: np.ndarray, base_rotation: np.ndarray | None = None,
                        rules=None, robot=None) -> dict[str, np.ndarray]:
    """Human link vectors each in its mother link's GA-LVVJ frame, for the LLF.

    Upper arm in its side's upper-torso frame, lower arm in the upper-arm frame, thigh in its
    side's lower-torso frame, tibia in the thigh frame (all from ``mapping.galvvj_angles`` with
    the paper's segmented torso, whatever variant the targets were mapped with), head in the
    mean upper-torso frame GA-LVVJ reads the head pitch in, torso in the human base frame.

    Args:
        points_m: ``(n, 25, 3)`` Kinect camera-space points, m.
        base_rotation: ``(n, 3, 3)`` human base frames (default :func:`human_base_frame`).
        rules: the mapping's :class:`~imitate_eval.mapping.AngleRules` (the child frames follow
            its continued angles).
        robot: the robot whose axes the mother frames are built on (default NAO's): the upper
            arm's frame is the upper torso's turned by the robot's two shoulder joints, and so
            on, as the robot's own link frames are.

    Returns:
        link -> ``(n, 3)`` vector in the mother link's frame, m.
    """
    points_m = _points(points_m)
    if base_rotation is None:
        base_rotation = human_base_frame(points_m)[0]
    mothers = {**_human_mother_frames(points_m, rules, robot), "Torso": base_rotation}
    vectors = human_link_vectors(points_m)
    return {link: _in_frame(mothers[link], vectors[link]) for link in LINKS}


# --------------------------------------------------------------------------------------------
# Whole evaluation
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class SimilarityResult:
    """WBF and LLF of one run.

    Attributes:
        wbf, llf: ``(n,)`` indices R_W (eq. 44) and R_L (eq. 46) per frame; NaN only where no
            link could be compared.
        wbf_links, llf_links: ``(n, 10)`` coefficients r_w (eq. 43) and r_L (eq. 45), columns
            in ``links`` order; NaN where that link is missing in that frame.
        links: the link names (:data:`LINKS`).
    """

    wbf: np.ndarray
    llf: np.ndarray
    wbf_links: np.ndarray
    llf_links: np.ndarray
    links: tuple[str, ...] = LINKS

    @property
    def n_frames(self) -> int:
        return len(self.wbf)

    def columns(self) -> dict[str, np.ndarray]:
        """The frames.parquet columns: ``wbf``, ``llf``, ``wbf_<link>``, ``llf_<link>``."""
        out = {"wbf": self.wbf, "llf": self.llf}
        out.update({f"wbf_{link}": self.wbf_links[:, k] for k, link in enumerate(self.links)})
        out.update({f"llf_{link}": self.llf_links[:, k] for k, link in enumerate(self.links)})
        return out


def evaluate_similarity(robot, q_batch: np.ndarray, points_m: np.ndarray,
                        rules=None) -> SimilarityResult:
    """WBF and LLF of the robot's configurations against the demonstrator's skeleton.

    Args:
        robot: a :class:`~imitate_eval.robot.Robot`.
        q_batch: ``(n, nq)`` robot configurations in the world frame (z up), one per frame.
        points_m: ``(n, 25, 3)`` Kinect camera-space points of the same frames, m (levelled:
            camera +y is the vertical of the human base frame).
        rules: the mapping's :class:`~imitate_eval.mapping.AngleRules`, so that the human
            mother frames are the mapping's own.

    Returns:
        A :class:`SimilarityResult` with one row per frame.
    """
    points_m = _points(points_m)
    q_batch = _configurations(robot, q_batch)
    if len(q_batch) != len(points_m):
        raise ValueError(f"{len(q_batch)} robot configurations for {len(points_m)} skeleton "
                         f"frames")
    R_human, _ = human_base_frame(points_m)
    human = human_link_vectors(points_m)
    # One forward-kinematics pass for the links and the soles (the base frame's).
    rotations, sole_rotations, sole_origins = robot.link_rotations_and_sole_poses_batch(q_batch)
    R_robot, _ = _base_frame_from_soles(sole_rotations, sole_origins)
    robot_world = _robot_vectors(rotations, getattr(robot, "link_axes", None))

    wbf_index, wbf_links = wbf({k: _in_frame(R_human, v) for k, v in human.items()},
                               {k: _in_frame(R_robot, v) for k, v in robot_world.items()})
    on_axes = robot if getattr(robot, "structure", None) is not None else None
    llf_index, llf_links = llf(human_local_vectors(points_m, R_human, rules, on_axes),
                               _local(robot_world, {**rotations, "base": R_robot},
                                      _robot_mothers(rotations)))
    return SimilarityResult(wbf_index, llf_index, wbf_links, llf_links, LINKS)
