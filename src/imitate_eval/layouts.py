"""Skeletons of other body trackers as tables, and the one conversion to the session's skeleton.

A session holds Kinect v2's 25 joints in metres, Kinect v2 camera space (:mod:`skeleton`,
``docs/session-format.md``). Other trackers differ in four ways, and a :class:`SkeletonLayout`
states each as data: the tracker's joints in its own order, which of them stands for each Kinect
v2 joint, the rotation from its camera axes to Kinect v2's, its length unit, and what its
per-joint confidence levels mean as Kinect tracking states. A Kinect v2 joint a tracker lacks
may be *derived* (:class:`DerivedJoint`): estimated from joints it has, by a formula that is data
too, and marked inferred. :func:`to_kinect_v2` converts any layout, so a third tracker is a third
table, not code. ``docs/session-format.md`` ("Skeleton layouts") documents each choice below with
its sources.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

import numpy as np

from .skeleton import JOINT_INDEX, KINECT_JOINTS, N_JOINTS, TrackingState

#: No rotation: the tracker already uses Kinect v2 camera space.
IDENTITY_AXES = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))


@dataclass(frozen=True)
class DerivedJoint:
    """A Kinect v2 joint estimated from others: ``joint = sum_k weights[k] * point_k``.

    The weights sum to 1 (an affine combination), so the estimate moves with the body under
    any translation and rotation and does not depend on the unit or the camera axes.

    Attributes:
        joint: the Kinect v2 joint estimated.
        weights: Kinect v2 joint -> weight.
        basis: how the weights were found, for the documentation.
    """

    joint: str
    weights: Mapping[str, float]
    basis: str = ""

    def __post_init__(self) -> None:
        unknown = [k for k in (self.joint, *self.weights) if k not in JOINT_INDEX]
        if unknown:
            raise ValueError(f"derived {self.joint}: unknown joints {unknown}")
        if self.joint in self.weights:
            raise ValueError(f"derived {self.joint}: the joint is among its own inputs")
        if not np.isclose(sum(self.weights.values()), 1.0, rtol=0, atol=1e-12):
            raise ValueError(f"derived {self.joint}: weights that do not sum to 1")
        object.__setattr__(self, "weights", MappingProxyType(dict(self.weights)))


#: SpineShoulder from the spine: ``0.59 Neck + 0.57 SpineMid - 0.16 SpineBase``, i.e. Neck +
#: 0.57 (SpineMid - Neck) - 0.16 (SpineBase - Neck). Fitted by least squares on the frames of the
#: real Kinect v2 recordings in ``datasets/real/`` where the four joints are tracked; on each
#: recording, with the weights fitted on the three others, the estimate lies 0.5 mm from Kinect's
#: own SpineShoulder on average (``benchmarks/spine_shoulder_estimate.py``; the figures and the
#: alternatives measured are in ``docs/session-format.md``).
SPINE_SHOULDER_FROM_SPINE = DerivedJoint(
    joint="SpineShoulder", weights={"Neck": 0.59, "SpineMid": 0.57, "SpineBase": -0.16},
    basis="least squares on the real Kinect v2 recordings of datasets/real/")

#: The estimates a layout gets by default for the Kinect v2 joints it has no source for.
DERIVED_JOINTS: tuple[DerivedJoint, ...] = (SPINE_SHOULDER_FROM_SPINE,)


@dataclass(frozen=True)
class SkeletonLayout:
    """One tracker's skeleton, and how it becomes the session's 25 Kinect v2 joints.

    Attributes:
        name: the tracker, for messages and documentation.
        joints: the tracker's joint names, in the order its files list them.
        kinect_source: Kinect v2 joint name -> the tracker joint that stands for it. A Kinect
            joint missing here has no counterpart: it is NaN with state 0 (not tracked).
        axes_to_kinect: rows of R, with ``p_kinect = R @ p_tracker``; a proper rotation, so no
            conversion mirrors a body (which would swap its left and right).
        metres_per_unit: the tracker's length unit in metres.
        state_of_confidence: the Kinect tracking state of each confidence level (index = level),
            or None where the tracker reports none (then a joint with coordinates is tracked).
        aliases: other spellings of joint names found in files and documentation.
        derived: the Kinect v2 joints without a source that are estimated from others (inferred,
            state 1). None (the default): those of :data:`DERIVED_JOINTS` that the layout lacks
            and whose inputs it has; ``()`` for none.
    """

    name: str
    joints: tuple[str, ...]
    kinect_source: Mapping[str, str]
    axes_to_kinect: tuple[tuple[float, float, float], ...] = IDENTITY_AXES
    metres_per_unit: float = 1.0
    state_of_confidence: tuple[TrackingState, ...] | None = None
    aliases: Mapping[str, str] = field(default_factory=dict)
    derived: tuple[DerivedJoint, ...] | None = None

    def __post_init__(self) -> None:
        unknown = [k for k in self.kinect_source if k not in JOINT_INDEX]
        absent = [v for v in self.kinect_source.values() if v not in self.joints]
        if unknown or absent or len(set(self.joints)) != len(self.joints):
            raise ValueError(f"layout {self.name}: unknown Kinect joints {unknown}, unknown "
                             f"tracker joints {absent}, or a joint listed twice")
        rotation = np.asarray(self.axes_to_kinect, dtype=np.float64)
        if rotation.shape != (3, 3) or not np.allclose(rotation @ rotation.T, np.eye(3)) \
                or not np.isclose(np.linalg.det(rotation), 1.0):
            raise ValueError(f"layout {self.name}: axes_to_kinect is not a proper rotation")
        object.__setattr__(self, "kinect_source", MappingProxyType(dict(self.kinect_source)))
        object.__setattr__(self, "aliases", MappingProxyType(dict(self.aliases)))
        if self.derived is None:
            derived = tuple(d for d in DERIVED_JOINTS if d.joint not in self.kinect_source
                            and all(k in self.kinect_source for k in d.weights))
        else:
            derived = tuple(self.derived)
            for d in derived:
                if d.joint in self.kinect_source:
                    raise ValueError(f"layout {self.name}: derived {d.joint} has a source of "
                                     f"its own")
                if any(k not in self.kinect_source for k in d.weights):
                    raise ValueError(f"layout {self.name}: derived {d.joint} needs a joint "
                                     f"the layout has no source for")
        object.__setattr__(self, "derived", derived)

    @property
    def n_joints(self) -> int:
        return len(self.joints)

    @property
    def source_index(self) -> np.ndarray:
        """``(25,)`` index into :attr:`joints` of each Kinect v2 joint's source, -1 for none."""
        position = {name: k for k, name in enumerate(self.joints)}
        return np.array([position.get(self.kinect_source.get(name, ""), -1)
                         for name in KINECT_JOINTS], dtype=np.int64)

    def joint_position(self, name: str) -> int | None:
        """Index into :attr:`joints` of a joint name as files spell it (any case, an alias),
        or None."""
        key = name.strip().upper()
        key = self.aliases.get(key, key)
        for k, joint in enumerate(self.joints):
            if joint.upper() == key:
                return k
        return None


def to_kinect_v2(layout: SkeletonLayout, points: np.ndarray,
                 confidence: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The session's points and tracking states of a tracker's skeletons.

    Args:
        layout: the tracker's table.
        points: ``(n, J, 3)`` in the tracker's unit and camera axes, J = ``layout.n_joints``,
            NaN where a joint is missing.
        confidence: ``(n, J)`` whole confidence levels (indices into
            ``layout.state_of_confidence``, already checked by the reader), or None.

    Returns:
        ``points_m`` ``(n, 25, 3)`` in metres, Kinect v2 camera space, NaN for a Kinect joint
        without counterpart; ``joint_state`` ``(n, 25)`` int8: from the confidence table where
        levels are given, else 2 (tracked) where the three coordinates are not NaN and 0 where
        one is; 0 for a Kinect joint without counterpart. A derived joint
        (:attr:`SkeletonLayout.derived`) is its formula's point, state 1 (inferred), in the frames
        where every input is tracked or inferred and finite; NaN, state 0, in the others.
    """
    points = np.asarray(points, dtype=np.float64)
    n = points.shape[0]
    index = layout.source_index
    has_source = index >= 0
    rotation = np.asarray(layout.axes_to_kinect, dtype=np.float64)
    source = points[:, index[has_source]]
    if (np.abs(rotation).sum(axis=1) == 1).all() and np.isin(rotation, (-1.0, 0.0, 1.0)).all():
        # Axes swapped or turned round: exact, and an infinite value stays in its own axis
        # (a product with the matrix would spread it as NaN into the others).
        axis = np.abs(rotation).argmax(axis=1)
        rotated = source[..., axis] * rotation[np.arange(3), axis]
    else:
        with np.errstate(invalid="ignore"):
            rotated = source @ rotation.T  # R applied to every point
    points_m = np.full((n, N_JOINTS, 3), np.nan)
    points_m[:, has_source] = rotated * layout.metres_per_unit
    state = np.zeros((n, N_JOINTS), dtype=np.int8)
    if confidence is not None and layout.state_of_confidence is not None:
        # The tracker's word stands, even for a missing coordinate: the session's checks then
        # name a "tracked" joint without coordinates instead of hiding it.
        table = np.asarray([int(s) for s in layout.state_of_confidence], dtype=np.int8)
        state[:, has_source] = table[np.asarray(confidence, dtype=np.int64)[:, index[has_source]]]
    else:
        # As a session without J_state: missing (NaN) is not tracked, anything else tracked
        # (an infinite value is then reported, never taken for a missing one).
        missing = np.isnan(points_m[:, has_source]).any(axis=2)
        state[:, has_source] = np.where(missing, TrackingState.NOT_TRACKED, TrackingState.TRACKED)
    for derived in layout.derived:
        inputs = [JOINT_INDEX[name] for name in derived.weights]
        weights = np.array(list(derived.weights.values()))
        known = (state[:, inputs] > TrackingState.NOT_TRACKED).all(axis=1) \
            & np.isfinite(points_m[:, inputs]).all(axis=(1, 2))
        j = JOINT_INDEX[derived.joint]
        points_m[known, j] = np.einsum("k,nkc->nc", weights, points_m[known][:, inputs])
        state[known, j] = TrackingState.INFERRED
    return points_m, state


# ---------------------------------------------------------------------------------------------
# The tables


#: Kinect v2 itself: the identity (every other layout is checked against the same function).
KINECT_V2 = SkeletonLayout(name="Kinect v2", joints=KINECT_JOINTS,
                           kinect_source={name: name for name in KINECT_JOINTS})

#: ExerciseCheck keeps node-kinect2 body records with JointType 0..19 only: it drops
#: SpineShoulder (20) and the hand tips and thumbs (21..24) before storing them. SpineShoulder,
#: which the mapping needs, is derived (the default :data:`DERIVED_JOINTS`); the hand tips and
#: thumbs, which nothing maps, stay missing.
KINECT_V2_FIRST_20 = SkeletonLayout(name="Kinect v2 without SpineShoulder, hand tips, thumbs",
                                    joints=KINECT_JOINTS[:20],
                                    kinect_source={name: name for name in KINECT_JOINTS[:20]})

#: Azure Kinect Body Tracking SDK joints in ``k4abt_joint_id_t`` order (K4ABT_JOINT_PELVIS = 0
#: ... K4ABT_JOINT_EAR_RIGHT = 31), spelled as the SDK samples write them into files.
AZURE_KINECT_JOINTS: tuple[str, ...] = (
    "PELVIS", "SPINE_NAVEL", "SPINE_CHEST", "NECK",
    "CLAVICLE_LEFT", "SHOULDER_LEFT", "ELBOW_LEFT", "WRIST_LEFT", "HAND_LEFT", "HANDTIP_LEFT",
    "THUMB_LEFT",
    "CLAVICLE_RIGHT", "SHOULDER_RIGHT", "ELBOW_RIGHT", "WRIST_RIGHT", "HAND_RIGHT",
    "HANDTIP_RIGHT", "THUMB_RIGHT",
    "HIP_LEFT", "KNEE_LEFT", "ANKLE_LEFT", "FOOT_LEFT",
    "HIP_RIGHT", "KNEE_RIGHT", "ANKLE_RIGHT", "FOOT_RIGHT",
    "HEAD", "NOSE", "EYE_LEFT", "EAR_LEFT", "EYE_RIGHT", "EAR_RIGHT",
)

#: Azure Kinect -> Kinect v2. Each Kinect v2 joint has exactly one Azure counterpart; the
#: clavicles, nose, eyes and ears have none in Kinect v2 and are dropped.
AZURE_KINECT = SkeletonLayout(
    name="Azure Kinect Body Tracking",
    joints=AZURE_KINECT_JOINTS,
    kinect_source={
        "SpineBase": "PELVIS",           # both: the centre between the hips
        "SpineMid": "SPINE_NAVEL",       # the spine at the navel, between pelvis and chest
        "SpineShoulder": "SPINE_CHEST",  # Azure's chest sits lower than Kinect's point between
                                         # the shoulders: the nearest joint of the upper spine
        "Neck": "NECK",
        "Head": "HEAD",
        **{f"{part}{side}": f"{azure}_{side.upper()}" for side in ("Left", "Right")
           for part, azure in (("Shoulder", "SHOULDER"), ("Elbow", "ELBOW"),
                               ("Wrist", "WRIST"), ("Hand", "HAND"), ("HandTip", "HANDTIP"),
                               ("Thumb", "THUMB"), ("Hip", "HIP"), ("Knee", "KNEE"),
                               ("Ankle", "ANKLE"), ("Foot", "FOOT"))},
    },
    # Azure's depth camera: x right, y down, z forward (as seen from the camera); Kinect v2:
    # x to the sensor's left, y up, z forward. A half turn about z, no mirror.
    axes_to_kinect=((-1.0, 0.0, 0.0), (0.0, -1.0, 0.0), (0.0, 0.0, 1.0)),
    metres_per_unit=0.001,
    # K4ABT_JOINT_CONFIDENCE_NONE (out of range), LOW (not observed, predicted), MEDIUM, HIGH.
    state_of_confidence=(TrackingState.NOT_TRACKED, TrackingState.INFERRED,
                         TrackingState.TRACKED, TrackingState.TRACKED),
    # The Microsoft documentation's joint table spells the navel "NAVAL"; the SDK "NAVEL".
    aliases={"SPINE_NAVAL": "SPINE_NAVEL"},
)

#: Every layout, by name (documentation and tests walk them).
LAYOUTS: dict[str, SkeletonLayout] = {layout.name: layout
                                      for layout in (KINECT_V2, KINECT_V2_FIRST_20, AZURE_KINECT)}

