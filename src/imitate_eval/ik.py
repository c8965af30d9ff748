"""A numerical inverse-kinematics mapping: the baseline the paper compares GA-LVVJ with.

Section 7.1.1 of the paper reports 0.033 ms per frame for GA-LVVJ against 1.04 ms for "typical
numerical IK solvers such as [21]" (Koenemann, Burget and Bennewitz 2014, who match the robot's
limb end points to the human's, scaled to the robot). This module is such a solver, built on
pink (differential IK on Pinocchio) with the daqp QP solver through qpsolvers:

1. **Targets** (:func:`ik_targets`). Per frame, one torso frame is built from the human torso
   (the single torso frame of ref. 28, :func:`imitate_eval.mapping.torso_frames` with
   ``torso="single"``: z along SpineBase->SpineShoulder, y along the shoulder line). Each human
   limb segment (shoulder->elbow, elbow->wrist, hip->knee, knee->ankle) is expressed in it,
   scaled to the robot's own segment length and chained from the robot's shoulder or hip
   joint, so the 8 targets (elbows, wrists, knees, ankles) are points in the robot's torso
   frame that the robot could reach if its joints allowed.
2. **Solve** (:func:`solve_ik`). On a fixed-base model with only the 14 joints GA-LVVJ itself
   decides (shoulders, elbows, hip roll and pitch, knees; every other joint locked at the
   paper's initial posture), each frame runs at most ``max_iterations`` pink steps, warm-started
   from the previous frame's solution: 8 position-only :class:`pink.FrameTask` s, a
   low-weight :class:`pink.PostureTask` towards the initial posture (it settles joints that the
   points leave undetermined, e.g. ElbowYaw of a straight arm) and pink's configuration limits.
3. **Targets for the robot** (:func:`map_session_ik`). The IK angles replace GA-LVVJ's for
   those 14 joints; the ankles follow GA-LVVJ's rule (feet parallel to the lower torso:
   AnklePitch = -(HipPitch + KneePitch), AnkleRoll = -HipRoll) applied to the IK's angles; the
   head, wrists and hands keep GA-LVVJ's values. HipYawPitch stays 0 as in GA-LVVJ (on NAO it
   is one motor for both legs).

The human reference (``human_rad``) of this variant is GA-LVVJ's human skeleton model, so that
robot-versus-human errors of every variant are measured against the same angles: IK only
produces targets. Its settings are :class:`IKSettings` (documented in docs/compare.md).
"""

from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import pinocchio as pin

from .config import Config
from .errors import ImitateEvalError, RobotModelError
from .mapping import GALVVJ_JOINTS, MappingResult, map_session, torso_frames
from .skeleton import JOINT_INDEX

if TYPE_CHECKING:
    from .robot import Robot
    from .session import Session

#: The robot keypoints the IK matches, in the order of the target arrays.
IK_KEYPOINTS: tuple[str, ...] = ("LElbow", "LWrist", "RElbow", "RWrist",
                                 "LKnee", "LAnkle", "RKnee", "RAnkle")

#: keypoint -> (robot keypoint it hangs from, human segment start, human segment end).
#: A segment's target is its parent's target (or the robot's own shoulder/hip) plus the human
#: segment direction times the robot segment length; parents come first in IK_KEYPOINTS.
_CHAIN: dict[str, tuple[str, str, str]] = {
    f"{p}{part}": (f"{p}{parent}", f"{start}{side}", f"{end}{side}")
    for p, side in (("L", "Left"), ("R", "Right"))
    for part, parent, start, end in (("Elbow", "Shoulder", "Shoulder", "Elbow"),
                                     ("Wrist", "Elbow", "Elbow", "Wrist"),
                                     ("Knee", "Hip", "Hip", "Knee"),
                                     ("Ankle", "Knee", "Knee", "Ankle"))
}

#: Canonical joints whose values the IK decides, and the keypoints each depends on.
_LIMB_KEYPOINTS = {"Shoulder": ("Elbow", "Wrist"), "Elbow": ("Wrist",),
                   "Hip": ("Knee", "Ankle"), "Knee": ("Ankle",)}


@dataclass(frozen=True)
class IKSettings:
    """Settings of the differential-IK baseline (see docs/compare.md for the reasoning).

    Attributes:
        max_iterations: pink steps per Kinect frame at most.
        first_frame_iterations: pink steps at most for the first frame, which starts cold from
            the initial posture instead of the previous frame's solution.
        step_tolerance_rad: stop a frame's iterations once no joint moves more than this.
        dt_s: pink's integration step; velocity = displacement / dt, so with only configuration
            limits (no velocity limits) it does not change the result. The Kinect frame period.
        position_cost: weight of each keypoint's position error, [cost] / m.
        posture_cost: weight of the posture task towards the initial posture, [cost] / rad.
        damping: pink's Tikhonov regularisation of the displacement.
        task_gain: pink's task gain (1: dead-beat, the whole error is corrected in one step).
        config_limit_gain: pink's ConfigurationLimit gain (fraction of the distance to a limit
            one step may cover).
        start_margin_rad: the initial posture is moved this far inside the joint limits (pink
            refuses a start outside them; NAO's ElbowRoll stops at +-0.0349, not 0).
        solver: the qpsolvers backend.
    """

    max_iterations: int = 3
    first_frame_iterations: int = 50
    step_tolerance_rad: float = 1e-5
    dt_s: float = 1.0 / 30.0
    position_cost: float = 1.0
    posture_cost: float = 1e-3
    damping: float = 1e-8
    task_gain: float = 1.0
    config_limit_gain: float = 0.5
    start_margin_rad: float = 1e-3
    solver: str = "daqp"


@dataclass(frozen=True)
class IKModel:
    """The fixed-base reduced model the IK runs on, and the robot figures the targets need.

    Attributes:
        robot_joint_names: robot joints the IK decides, in the order of :attr:`model`'s q.
        model: Pinocchio model, root = the robot's torso frame, those joints only.
        frame_names: the model's frames of :data:`IK_KEYPOINTS`.
        anchor_m: robot keypoint -> its position at the initial posture, torso frame (m); used
            for the shoulders and hips the limbs hang from.
        segment_length_m: IK keypoint -> robot length of the segment ending there (m).
        q_start: the model's start configuration (initial posture inside the limits), rad.
        start_m: ``(8, 3)`` the IK keypoints at ``q_start``, torso frame (m): the targets
            before the first frame that defines them.
    """

    robot_joint_names: tuple[str, ...]
    model: Any
    frame_names: tuple[str, ...]
    anchor_m: dict[str, np.ndarray]
    segment_length_m: dict[str, float]
    q_start: np.ndarray = field(repr=False)
    start_m: np.ndarray = field(repr=False)


def build_ik_model(robot: Robot, settings: IKSettings | None = None) -> IKModel:
    """The reduced fixed-base model of ``robot`` for :func:`solve_ik` (about 1 ms to build)."""
    settings = IKSettings() if settings is None else settings
    missing = [c for c in GALVVJ_JOINTS if c not in robot.canonical]
    if missing:
        raise RobotModelError(f"robot {robot.name} has no joint for {', '.join(missing)}; the "
                              f"ik variant needs every joint GA-LVVJ decides")
    free = [robot.canonical[c][0] for c in GALVVJ_JOINTS]
    needed = set(IK_KEYPOINTS) | {parent for parent, _, _ in _CHAIN.values()}
    absent = sorted(needed - set(robot.keypoint_names))
    if absent:
        raise RobotModelError(f"robot {robot.name} has no keypoints {', '.join(absent)}")

    angles0 = np.asarray(robot.initial_joint_angles(), dtype=float)
    q_full = robot.full_configuration(robot.configuration(angles0))  # base at the origin
    # pin.buildReducedModel looks frames up by name and refuses duplicates (NAO's URDF names a
    # link and a joint "LAnklePitch"): work on a copy whose duplicate non-joint frames are
    # renamed.
    model = pin.Model(robot.model)
    counts = Counter(frame.name for frame in model.frames)
    for i in range(len(model.frames)):
        frame = model.frames[i]
        if counts[frame.name] > 1 and frame.type != pin.FrameType.JOINT:
            frame.name = f"{frame.name}#{int(frame.type)}"
            model.frames[i] = frame
    locked = [j for j in range(1, model.njoints) if model.names[j] not in free]
    reduced = pin.buildReducedModel(model, locked, q_full)
    order = list(reduced.names)[1:]

    keypoints = dict(zip(robot.keypoint_names, robot.keypoints_batch(
        robot.configuration(angles0)[None])[0], strict=True))
    lengths = {kp: float(np.linalg.norm(keypoints[kp] - keypoints[parent]))
               for kp, (parent, _, _) in _CHAIN.items()}
    anchors = {parent: keypoints[parent].copy() for parent, _, _ in _CHAIN.values()}

    lower = np.asarray(reduced.lowerPositionLimit, dtype=float)
    upper = np.asarray(reduced.upperPositionLimit, dtype=float)
    margin = np.minimum(settings.start_margin_rad, (upper - lower) / 2)
    q_start = np.clip(angles0[[robot.joint_index[name] for name in order]], lower + margin,
                      upper - margin)
    data = reduced.createData()
    pin.framesForwardKinematics(reduced, data, q_start)
    frame_names = tuple(f"keypoint_{kp}" for kp in IK_KEYPOINTS)
    start_m = np.array([data.oMf[reduced.getFrameId(name)].translation for name in frame_names])
    return IKModel(
        robot_joint_names=tuple(order),
        model=reduced,
        frame_names=frame_names,
        anchor_m=anchors,
        segment_length_m=lengths,
        q_start=q_start,
        start_m=start_m,
    )


def ik_targets(points_m: np.ndarray, ik_model: IKModel, *, degenerate_sin: float = 1e-3
               ) -> tuple[np.ndarray, np.ndarray]:
    """The 8 IK targets of every frame, in the robot's torso frame.

    Args:
        points_m: ``(n, 25, 3)`` Kinect camera-space metres; NaN where a point must not be used.
        ik_model: from :func:`build_ik_model` (robot anchors and segment lengths).
        degenerate_sin: passed to the torso frame (see :func:`imitate_eval.mapping.torso_frames`).

    Returns:
        ``(n, 8, 3)`` targets (m, robot torso frame, order of :data:`IK_KEYPOINTS`) and
        ``(n, 8)`` bool "held": a point or the torso frame was missing, so the target keeps its
        last defined value (before the first one: the robot's initial posture).
    """
    points_m = np.asarray(points_m, dtype=np.float64)
    # Columns of R are the torso axes in camera coordinates; R^T takes camera to torso.
    R_torso_to_camera = torso_frames(points_m, torso="single",
                                     degenerate_sin=degenerate_sin)["left_upper"]
    n = points_m.shape[0]
    targets = np.empty((n, len(IK_KEYPOINTS), 3))
    held = np.empty((n, len(IK_KEYPOINTS)), dtype=bool)
    for k, kp in enumerate(IK_KEYPOINTS):
        parent, start, end = _CHAIN[kp]
        segment_camera = points_m[:, JOINT_INDEX[end]] - points_m[:, JOINT_INDEX[start]]
        segment_torso = np.einsum("nji,nj->ni", R_torso_to_camera, segment_camera)
        length = np.linalg.norm(segment_torso, axis=1, keepdims=True)
        ok = np.isfinite(segment_torso).all(axis=1) & (length[:, 0] > 1e-9)
        if parent in IK_KEYPOINTS:
            parent_m = targets[:, IK_KEYPOINTS.index(parent)]
            ok &= ~held[:, IK_KEYPOINTS.index(parent)]
        else:
            parent_m = ik_model.anchor_m[parent]
        with np.errstate(invalid="ignore", divide="ignore"):
            raw = parent_m + ik_model.segment_length_m[kp] * (segment_torso / length)
        targets[:, k] = _hold_rows(raw, ok, ik_model.start_m[k])
        held[:, k] = ~ok
    return targets, held


def _hold_rows(values: np.ndarray, ok: np.ndarray, initial: np.ndarray) -> np.ndarray:
    """Forward-fill the rows of ``values (n, 3)`` where ``ok (n,)`` is False; ``initial`` first."""
    last = np.maximum.accumulate(np.where(ok, np.arange(len(ok)), -1))
    return np.where((last >= 0)[:, None], values[np.maximum(last, 0)], initial)


@dataclass(frozen=True)
class IKSolution:
    """The result of :func:`solve_ik` for ``n`` frames.

    Attributes:
        joint_names: robot joints solved (``IKModel.robot_joint_names``).
        angles_rad: ``(n, k)`` joint angles, inside the joint limits.
        position_error_m: ``(n, 8)`` distance of each keypoint to its target after solving.
        iterations: ``(n,)`` pink steps taken per frame.
        seconds: wall time of the solve loop.
    """

    joint_names: tuple[str, ...]
    angles_rad: np.ndarray
    position_error_m: np.ndarray
    iterations: np.ndarray
    seconds: float


def solve_ik(targets_m: np.ndarray, ik_model: IKModel, settings: IKSettings | None = None,
             *, frames: np.ndarray | None = None) -> IKSolution:
    """Differential IK over a sequence of target sets, warm-started frame to frame.

    Args:
        targets_m: ``(n, 8, 3)`` keypoint targets in the robot torso frame (m), finite.
        ik_model: from :func:`build_ik_model`.
        settings: :class:`IKSettings` (defaults if None).
        frames: ``(n,)`` frame numbers for error messages (default 0..n-1).

    Raises:
        ImitateEvalError: pink failed at some frame (no QP solution, or a start outside the
            limits).
    """
    import pink
    from pink.limits import ConfigurationLimit

    settings = IKSettings() if settings is None else settings
    targets_m = np.asarray(targets_m, dtype=float)
    n = targets_m.shape[0]
    frames = np.arange(n) if frames is None else np.asarray(frames)
    model = ik_model.model
    configuration = pink.Configuration(model, model.createData(), ik_model.q_start)
    point_tasks = [pink.FrameTask(name, position_cost=settings.position_cost,
                                  orientation_cost=0.0, gain=settings.task_gain)
                   for name in ik_model.frame_names]
    posture = pink.PostureTask(cost=settings.posture_cost)
    posture.set_target(ik_model.q_start)
    tasks = [*point_tasks, posture]
    limits = [ConfigurationLimit(model, config_limit_gain=settings.config_limit_gain)]
    frame_ids = [model.getFrameId(name) for name in ik_model.frame_names]

    angles = np.empty((n, model.nq))
    errors = np.empty((n, len(frame_ids)))
    iterations = np.zeros(n, dtype=np.int64)
    identity = np.eye(3)
    started = time.perf_counter()
    for i in range(n):
        for task, target in zip(point_tasks, targets_m[i], strict=True):
            task.set_target(pin.SE3(identity, target))
        budget = settings.first_frame_iterations if i == 0 else settings.max_iterations
        for _ in range(budget):
            try:
                velocity = pink.solve_ik(configuration, tasks, settings.dt_s,
                                         solver=settings.solver, damping=settings.damping,
                                         limits=limits)
            except pink.PinkError as exc:
                raise ImitateEvalError(f"ik variant: pink failed at frame {int(frames[i])} "
                                       f"({type(exc).__name__}: {exc})") from None
            configuration.integrate_inplace(velocity, settings.dt_s)
            iterations[i] += 1
            if np.max(np.abs(velocity)) * settings.dt_s < settings.step_tolerance_rad:
                break
        angles[i] = configuration.q
        placements = configuration.data.oMf
        errors[i] = [np.linalg.norm(placements[f].translation - t)
                     for f, t in zip(frame_ids, targets_m[i], strict=True)]
    seconds = time.perf_counter() - started
    return IKSolution(ik_model.robot_joint_names, angles, errors, iterations, seconds)


def _keypoints_deciding(canonical_joint: str) -> list[int]:
    """Columns of :data:`IK_KEYPOINTS` whose targets decide a joint (e.g. LElbowYaw: LWrist)."""
    side, rest = canonical_joint[0], canonical_joint[1:]
    limb = next(limb for limb in _LIMB_KEYPOINTS if rest.startswith(limb))
    return [IK_KEYPOINTS.index(f"{side}{kp}") for kp in _LIMB_KEYPOINTS[limb]]


def targets_with(reference: MappingResult, robot: Robot, angles: dict[str, np.ndarray],
                 held: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """GA-LVVJ's targets (``reference``) with the 14 GA-LVVJ joints replaced by ``angles``
    (canonical NAO names, NAO's convention), the ankles by GA-LVVJ's rule on them (the feet
    parallel to the lower torso: AnklePitch = -(HipPitch + KneePitch), AnkleRoll = -HipRoll),
    clamped to the robot's limits; and the degenerate flags, ``held`` added to the replaced
    joints'. Used by the variants that decide those joints their own way (``ik``, ``peer``)."""
    column = {name: j for j, name in enumerate(reference.joint_names)}
    target = reference.target_rad.copy()
    degenerate = reference.degenerate.copy()
    for c, values in angles.items():
        joint, sign, offset = robot.canonical[c]
        target[:, column[joint]] = sign * values + offset
        degenerate[:, column[joint]] |= held[c]
    for side in "LR":
        ankles = {f"{side}AnklePitch": -(angles[f"{side}HipPitch"] + angles[f"{side}KneePitch"]),
                  f"{side}AnkleRoll": -angles[f"{side}HipRoll"]}
        for c, value in ankles.items():
            if c in robot.canonical and robot.canonical[c][0] in column:
                joint, sign, offset = robot.canonical[c]
                target[:, column[joint]] = sign * value + offset
    robot_columns = [robot.joint_index[name] for name in reference.joint_names]
    target = np.clip(target, np.asarray(robot.lower_rad)[robot_columns],
                     np.asarray(robot.upper_rad)[robot_columns])
    return target, degenerate


def map_session_ik(session: Session, robot: Robot, config: Config | None = None, *,
                   settings: IKSettings | None = None) -> MappingResult:
    """Map a session with the IK baseline; the same result type as GA-LVVJ's mapping.

    ``human_rad``, ``inferred`` and ``valid`` are GA-LVVJ's (the human reference is the same
    for every variant); ``target_rad`` holds the IK's angles for the 14 GA-LVVJ joints, the
    ankle rule applied to them, and GA-LVVJ's values for every other joint, clamped to the
    robot's limits. ``mapping_us_per_frame`` times the IK alone (targets and solve), not the
    GA-LVVJ pass that supplies the human reference, nor the one-off model reduction.
    """
    config = Config() if config is None else config
    settings = IKSettings() if settings is None else settings
    reference = map_session(session, robot, config)
    ik_model = build_ik_model(robot, settings)

    started = time.perf_counter()
    usable = session.tracked
    if config.mapping.inferred_policy == "hold":
        usable = usable & ~session.inferred
    points_m = np.where(usable[:, :, None], session.points_m, np.nan)
    targets_m, held = ik_targets(points_m, ik_model, degenerate_sin=config.mapping.degenerate_sin)
    try:
        solution = solve_ik(targets_m, ik_model, settings, frames=session.frame)
    except ImitateEvalError as exc:
        raise ImitateEvalError(exc.message, path=session.source) from None

    canonical_of = {robot_joint: c for c, (robot_joint, _, _) in robot.canonical.items()}
    canonical_ik, held_ik = {}, {}
    for k, joint in enumerate(solution.joint_names):
        c = canonical_of[joint]
        _, sign, offset = robot.canonical[c]
        canonical_ik[c] = (solution.angles_rad[:, k] - offset) / sign
        held_ik[c] = held[:, _keypoints_deciding(c)].any(axis=1)
    target, degenerate = targets_with(reference, robot, canonical_ik, held_ik)
    elapsed = time.perf_counter() - started
    n = session.n_frames
    return MappingResult(
        joint_names=reference.joint_names,
        human_rad=reference.human_rad,
        target_rad=target,
        degenerate=degenerate,
        inferred=reference.inferred,
        valid=reference.valid,
        mapping_us_per_frame=1e6 * elapsed / n if n else 0.0,
    )
