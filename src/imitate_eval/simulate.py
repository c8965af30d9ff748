"""Closed-loop quasi-static simulation of the robot imitating the mapped targets.

Every ``balance.dt_s`` (20 ms, paper section 5) of session time the balance QP of
:mod:`imitate_eval.balance` turns the joint targets (interpolated between Kinect frames) into a
generalised velocity, which is integrated into the configuration, floating base included. The
process is quasi-static (paper section 5): the state at each instant is a static pose, balanced
when its COM projection lies inside the support polygon.

The loop is a state machine. What it carries from one 20-ms tick to the next is a
:class:`LoopState` (the mode, the configuration and its kinematics snapshot, the contacts, the
held postures, the walk's progress, the solver's warm start); one tick is the pure function
:func:`step` (``step(state, tick, context) -> (state, output)``), and a :class:`Recorder`
keeps the outputs the frames need. The modes (paper 4.2-4.4) are named states, each with its
transitions (:func:`transition` asks the current mode) and the QP tasks it adds:

=====================  =========  ==========================================================
state                  ``mode``   tasks and transitions
=====================  =========  ==========================================================
DoubleSupport          double     imitate; a walk -> Walking, a foot lift -> ShiftingCom
ShiftingCom            switch     COM task towards the support foot's centre; reached (or
                                  stopped safely inside) -> SingleSupport, request gone ->
                                  DoubleSupport
SingleSupport          single     one sole fixed, imitate; request gone -> LevellingSwingFoot
LevellingSwingFoot     switch     swing-sole task: level it, keep its height; level (or after
                                  LANDING_ORIENT_TIMEOUT_S: a forced landing) ->
                                  LoweringSwingFoot, same foot asked again -> SingleSupport
LoweringSwingFoot      switch     swing-sole task: lower it; touched -> DoubleSupport (the
                                  sole fixed flat where it landed)
Walking                walking    arms and legs held; the planned steps move the whole robot;
                                  done -> DoubleSupport
=====================  =========  ==========================================================

Soles in contact stay put: the QP keeps their velocity zero, which holds them only to first
order, so after an integration whose step moved a sole chain the configuration is projected back
onto the contacts (:mod:`imitate_eval.contacts`) once the error exceeds STEP_PROJECTION_TOL;
every recorded frame is projected to PROJECTION_TOL. Frames are recorded at their own times (the
tick's state moved on by its velocity), not at the 20-ms ticks; the ticks store what their frames
need and the frames are assembled after the loop.

Every fallback is counted and flagged (:class:`Fallback`): contact projections that fail or do
not converge, corrections that had to move a joint held at its limit, joints left beyond their
limits, forced landings, Clarabel answers whose status is not ``Solved``.

Where the plan does not allow leg imitation, the legs hold their previous targets; during the
COM shift and the landing, the legs have no target of their own (they do what the task needs),
and after either the held leg posture is the one reached. A COM shift whose goal the joint
limits keep out of reach ends once the COM has stopped, safely inside the support foot; a shift
that cannot even get there keeps both feet down.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import math
import time
from dataclasses import dataclass, field
from enum import IntFlag
from typing import TYPE_CHECKING, ClassVar, NamedTuple, Protocol

import numpy as np
import pinocchio

from . import balance
from .balance import (
    PATHS,
    BalanceQP,
    BalanceStep,
    SupportPolygon,
    build_qp,
    qp_layout,
    sole_corners_world,
    solve_qp,
    structured_step,
    support_polygon,
    warm_start_of,
)
from .balance_tasks import (
    ComInPolygon,
    ComVelocityTask,
    GroundClearance,
    JointLimits,
    SoleContacts,
    SoleTwistTask,
    imitation_tasks,
    support_constraints,
)
from .config import BalanceConfig
from .contacts import ContactProjector, ContactSet, Projection, ProjectionOutcome
from .errors import SessionInputError
from .kinematics import SIDES, Kinematics, KinematicsEvaluator
from .qp_kernels import (
    DUAL_FAILED,
    integrate_configuration,
    largest_magnitude,
    least_slack,
    point_signed_distance,
    support_tick,
    tick_target_velocity,
    warm_up,
)

if TYPE_CHECKING:
    import pandas as pd

    from .mapping import MappingResult
    from .modes import ModePlan
    from .robot import Robot

MODES = ("double", "switch", "single", "walking")

#: Between QP steps, correct only a sole drift above this (m, rad): the recorded frames are
#: projected to PROJECTION_TOL anyway, and a drift this small changes no QP row measurably.
STEP_PROJECTION_TOL = 1e-5
#: The swing sole has landed when its origin is this close to the ground (m).
LANDING_HEIGHT_TOL_M = 5e-4
#: Longest time spent turning the swing sole flat before it is lowered anyway (s).
LANDING_ORIENT_TIMEOUT_S = 1.0
#: The COM shift has stalled when the COM moved less than this in one period (m); also the
#: extra depth beyond d_s inside the support foot needed to lift the other foot then.
SHIFT_STALL_M = 1e-5
#: Fastest turn of the swing sole while landing (rad/s).
SWING_MAX_ANGULAR_SPEED = 1.0


class Fallback(IntFlag):
    """What a tick or a recorded frame had to fall back on (bit flags)."""

    #: A contact projection's correction equations could not be solved.
    PROJECTION_FAILED = 1
    #: A contact projection was still off by more than PROJECTION_TOL after its iterations.
    PROJECTION_UNCONVERGED = 2
    #: A correction could close the soles only by moving joints held at their limits.
    LIMITS_RELEASED = 4
    #: A joint was left beyond its limit by more than the QP allows.
    JOINT_LIMIT = 8
    #: The swing sole was lowered while still tilted, after LANDING_ORIENT_TIMEOUT_S.
    FORCED_LANDING = 16
    #: Clarabel answered with a status other than Solved (certified AlmostSolved).
    CLARABEL_NOT_SOLVED = 32


#: frames.parquet columns of the fallbacks: a frame is flagged when one happened in a tick
#: since the previous frame, up to its own, or in its own projection.
FALLBACK_COLUMNS = {
    "fallback_projection": Fallback.PROJECTION_FAILED | Fallback.PROJECTION_UNCONVERGED,
    "fallback_joint_limit": Fallback.LIMITS_RELEASED | Fallback.JOINT_LIMIT,
    "fallback_forced_landing": Fallback.FORCED_LANDING,
    "fallback_clarabel": Fallback.CLARABEL_NOT_SOLVED,
}


@dataclass(frozen=True)
class FallbackCounts:
    """How often each fallback happened (summary.json ``fallbacks``): projections (between
    steps, at a landing or of a recorded frame) that failed, that did not converge, that had to
    release a joint held at its limit, that left a joint beyond its limit; forced landings;
    balancer steps by Clarabel status other than Solved."""

    projection_failures: int = 0
    projection_unconverged: int = 0
    limits_released: int = 0
    joint_limit_violations: int = 0
    forced_landings: int = 0
    clarabel_not_solved: dict[str, int] = field(default_factory=dict)

    def to_dict(self) -> dict[str, object]:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class SimulationResult:
    """The simulated robot, sampled at the input frame times.

    Attributes:
        time_s: ``(n,)`` frame times, seconds.
        q: ``(n, nq)`` robot configuration (Pinocchio layout, floating base first) at each frame.
        joint_names: the robot's actuated joints; ``robot_rad`` ``(n, n_joints)`` their angles.
        mode: ``(n,)`` ``"double"``, ``"switch"``, ``"single"`` or ``"walking"``.
        support: ``(n,)`` ``"both"``, ``"left"`` or ``"right"`` (the sole(s) in contact).
        com_m: ``(n, 3)`` world COM; ``com_margin_m`` ``(n,)`` signed distance of its ground
            projection to the support polygon's boundary (> 0 inside).
        base_x_m, base_y_m, base_yaw_rad: ``(n,)`` the torso's pose on the ground, in the frame of
            its starting pose (x forward, y left; yaw unwrapped).
        com_outside_support_steps: balancer steps whose COM projection was outside the polygon.
        n_steps: balancer steps run; clarabel_steps: those that needed Clarabel;
            active_set_steps: those whose optimum has a row coupling coordinates active (the
            ``active_set`` and ``cold_restart`` paths); steps_by_path: steps per
            :data:`~imitate_eval.balance.PATHS` entry; qp_solves: Schur systems solved by the
            structured solver, all steps together.
        mean_step_us: mean wall time of one step, kinematics, walk, contact projection and
            bookkeeping included (the frames' own projections after the loop are not).
        fallbacks: the counts of :class:`FallbackCounts`; frame_fallbacks ``(n,)`` the
            :class:`Fallback` flags of each frame.
    """

    time_s: np.ndarray
    q: np.ndarray
    joint_names: tuple[str, ...]
    robot_rad: np.ndarray
    mode: np.ndarray
    support: np.ndarray
    com_m: np.ndarray
    com_margin_m: np.ndarray
    base_x_m: np.ndarray
    base_y_m: np.ndarray
    base_yaw_rad: np.ndarray
    com_outside_support_steps: int
    n_steps: int
    clarabel_steps: int
    mean_step_us: float
    active_set_steps: int = 0
    steps_by_path: dict[str, int] = field(default_factory=dict)
    qp_solves: int = 0
    fallbacks: FallbackCounts = field(default_factory=FallbackCounts)
    frame_fallbacks: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))

    def fallback_columns(self) -> dict[str, np.ndarray]:
        """The frames.parquet flag columns of :data:`FALLBACK_COLUMNS`, ``(n,)`` bool each."""
        return {name: (self.frame_fallbacks & int(flags)) != 0
                for name, flags in FALLBACK_COLUMNS.items()}


# --------------------------------------------------------------------------- small geometry


def _rot_z(angle_rad: float) -> np.ndarray:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _yaw(rotation: np.ndarray) -> float:
    return math.atan2(rotation[1, 0], rotation[0, 0])


def _rotation_error(rotation: np.ndarray, rotation_goal: np.ndarray) -> np.ndarray:
    """World-aligned rotation vector ``(3,)`` taking ``rotation`` to ``rotation_goal``."""
    return pinocchio.log3(rotation_goal @ rotation.T)


def _tilt(rotation: np.ndarray) -> float:
    """Angle (rad) between a sole's orientation and the level one of the same yaw."""
    return float(np.linalg.norm(_rotation_error(rotation, _rot_z(_yaw(rotation)))))


def _flat(pose) -> tuple[np.ndarray, np.ndarray]:
    """The pose on the ground below ``pose``: same yaw and x-y, level, z = 0."""
    rotation, position = pose
    return _rot_z(_yaw(np.asarray(rotation))), np.array([position[0], position[1], 0.0])


def _base_pose(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(R, p)`` of the floating base in the world from Pinocchio's ``[p, quaternion xyzw]``."""
    x, y, z, w = q[3:7].tolist()     # Python floats: the same arithmetic, faster than numpy's
    rotation = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    return rotation / np.linalg.norm(q[3:7]) ** 2, np.array(q[:3], dtype=float)


def _base_yaw(q_rows: np.ndarray) -> np.ndarray:
    """``(n,)`` yaw of the base rotation of each row of ``(n, nq)`` configurations."""
    x, y, z, w = q_rows[:, 3:7].T
    norm2 = np.linalg.norm(q_rows[:, 3:7], axis=1) ** 2
    return np.arctan2(2 * (x * y + z * w) / norm2, (1 - 2 * (y * y + z * z)) / norm2)


def _ground_move(q: np.ndarray, rotation_z: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """The configuration moved rigidly on the ground: ``x -> rotation_z x + translation``."""
    # As robot.configuration(joint angles, new position, new rotation), without its checks,
    # in Python floats (this runs at every walking tick): the base quaternion (x, y, z, w) is
    # premultiplied by the yaw quaternion (0, 0, sin(a/2), cos(a/2)) of rotation_z, normalised.
    c, s = float(rotation_z[0, 0]), float(rotation_z[1, 0])
    px, py, pz, x, y, z, w = q[:7].tolist()
    tx, ty, tz = translation.tolist()
    half_cos = math.sqrt(max(0.5 * (1.0 + c), 0.0))
    if half_cos > 1e-6:
        half_sin = 0.5 * s / half_cos
    else:                                   # a half turn: a = pi
        half_cos, half_sin = 0.0, 1.0
    rx = half_cos * x - half_sin * y
    ry = half_cos * y + half_sin * x
    rz = half_cos * z + half_sin * w
    rw = half_cos * w - half_sin * z
    norm = math.sqrt(rx * rx + ry * ry + rz * rz + rw * rw)
    moved = q.copy()
    moved[:7] = (c * px - s * py + tx, s * px + c * py + ty, pz + tz,
                 rx / norm, ry / norm, rz / norm, rw / norm)
    return moved


# ------------------------------------------------------------------------------ the walk


class WalkProgress(NamedTuple):
    """Where the planned steps are: the next step's row, the fraction of it done, and the ground
    pose ``(x, y, yaw)`` at its start."""

    index: int = 0
    progress: float = 0.0
    start_pose: tuple[float, float, float] = (0.0, 0.0, 0.0)


def _walk_rows(steps: pd.DataFrame | None) -> list[list[float]]:
    """The planned steps as Python floats ``[start_s, end_s, dx_m, dy_m, dyaw_rad]``."""
    if steps is None or len(steps) == 0:
        return []
    return np.column_stack([np.asarray(steps[c], dtype=float) for c in (
        "start_time_s", "end_time_s", "dx_m", "dy_m", "dyaw_rad")]).tolist()


def walk_pending(walk: WalkProgress, rows: list, t_s: float) -> bool:
    """A step is under way, or due (its start time has come) but not yet taken."""
    return walk.progress > 0.0 or (walk.index < len(rows) and rows[walk.index][0] <= t_s)


def _step_pose(start_pose, s: float, dx: float, dy: float, dyaw: float):
    x0, y0, yaw0 = start_pose
    c, si = math.cos(yaw0), math.sin(yaw0)
    return (x0 + c * s * dx - si * s * dy, y0 + si * s * dx + c * s * dy, yaw0 + s * dyaw)


def walk_advance(walk: WalkProgress, rows: list, t_s: float, dt_s: float,
                 ground: tuple[float, float, float]):
    """The walk advanced by ``dt_s`` from ``t_s``: ``(walk, ground, moves)`` with the ground
    frame's increments ``moves`` as ``(rotation_z (3, 3), translation (3,))``. Each step runs
    at its planned rate, not before its start time, and only in walking mode (time outside it
    pauses the walk)."""
    moves = []
    now, end = t_s, t_s + dt_s
    index, progress, start_pose = walk
    while now < end - 1e-12 and index < len(rows):
        start, stop, dx, dy, dyaw = rows[index]
        if progress == 0.0:
            if start >= end:
                break
            now = max(now, start)
            start_pose = ground
        duration = max(stop - start, 1e-9)
        s0 = progress
        s1 = min(1.0, s0 + (end - now) / duration)
        now += (s1 - s0) * duration
        x0, y0, yaw0 = _step_pose(start_pose, s0, dx, dy, dyaw)
        x1, y1, yaw1 = pose1 = _step_pose(start_pose, s1, dx, dy, dyaw)
        # x -> R x + t taking the pose at s0 to the pose at s1: R = Rz(yaw1 - yaw0),
        # t = p1 - R p0.
        c, si = math.cos(yaw1 - yaw0), math.sin(yaw1 - yaw0)
        rotation = np.array([[c, -si, 0.0], [si, c, 0.0], [0.0, 0.0, 1.0]])   # _rot_z
        translation = np.array([x1 - (c * x0 - si * y0), y1 - (si * x0 + c * y0), 0.0])
        moves.append((rotation, translation))
        ground = pose1
        if s1 >= 1.0 - 1e-12:
            index, progress = index + 1, 0.0
        else:
            progress = s1
    return WalkProgress(index, progress, start_pose), ground, moves


# ------------------------------------------------------------------ what every tick reads


class Tick(NamedTuple):
    """The inputs of one balancer tick: its time, what the plan asks (from the latest frame
    received: the robot is causal) and the joint targets interpolated to it."""

    time_s: float
    #: The foot the plan asks to stand on ("left", "right"), or None for both feet.
    stand_on: str | None
    walk: bool
    legs_free: bool
    #: ``(n_joints,)`` the targets (rad) and their rate (rad/s) at this tick.
    target_rad: np.ndarray
    target_rate: np.ndarray
    #: The session's number of the latest frame (labels a solver failure).
    frame: int


@dataclass(frozen=True, eq=False)
class LoopContext:
    """What every tick reads and no tick changes: the robot, the settings, the kinematics and
    the projection, the QP's constant parts, the joint groups, the walk plan."""

    robot: Robot
    cfg: BalanceConfig
    evaluator: KinematicsEvaluator
    projector: ContactProjector
    joint_limits: JointLimits
    leg_mask: np.ndarray
    arm_mask: np.ndarray
    #: Velocity coordinates that move a sole: the floating base and the leg chains.
    chain: np.ndarray
    #: Where each sole belongs relative to the other, in the other's frame (the landing).
    home_offset: dict[str, np.ndarray]
    walk_rows: list
    #: The imitation tasks alone (a mode with no task of its own), for their layout's key
    #: (targets not read).
    joint_tasks: tuple = ()

    def contact_set(self, anchors) -> ContactSet:
        return ContactSet.of(self.robot, self.cfg.support_polygon, anchors)

    def constraints(self, contacts: ContactSet) -> tuple:
        """The QP's constraints of a contact set: the soles held (35), the joint limits (36),
        the ground under the others, the COM inside the polygon (36, 38-41)."""
        return support_constraints(contacts.sides, contacts.polygon, self.joint_limits,
                                   self.cfg.safety_margin_m)


class ModeState(Protocol):
    """A mode of the loop (the classes below): the output ``name`` of its frames, how the legs
    and arms are driven, its transitions (``next``: the new :class:`LoopState`, or the one
    given when nothing changes) and the QP tasks it adds to the joints' targets. A mode may
    also have ``balance(loop, tick, context, legs) -> Balanced``, its own balancer step (the
    compiled tick of the modes below without a task of their own); without one, the step is
    assembled from its tasks (:func:`assembled_balance`)."""

    name: ClassVar[str]
    legs: ClassVar[int]
    arms_held: ClassVar[bool]

    def next(self, loop: LoopState, tick: Tick, context: LoopContext) -> LoopState: ...

    def tasks(self, loop: LoopState, tick: Tick, context: LoopContext) -> tuple: ...


class LoopState(NamedTuple):
    """What the loop carries from one tick to the next (a NamedTuple: immutable, and made at
    every tick, where a frozen dataclass's constructor costs three times as much).

    Attributes:
        mode: the current mode state (one of the classes below).
        q: ``(nq,)`` the configuration; ``kinematics`` its snapshot.
        contacts: the soles held and their support polygon; ``constraints`` the QP's rows they
            make (:meth:`LoopContext.constraints`).
        leg_hold, arm_hold: ``(n_joints,)`` the postures held (only their legs', arms' entries
            are read).
        walk: the walk's progress; ground ``(x, y, yaw)`` the ground frame's pose (walks).
        solution: the previous step (the solver's warm start) or None.
        drifted: a sole drift below STEP_PROJECTION_TOL was left uncorrected.
        fallbacks: :class:`Fallback` flags of this tick so far (0 between ticks).
    """

    mode: ModeState
    q: np.ndarray
    kinematics: Kinematics
    contacts: ContactSet
    constraints: tuple
    leg_hold: np.ndarray
    arm_hold: np.ndarray
    walk: WalkProgress
    ground: tuple[float, float, float]
    solution: BalanceStep | None
    drifted: bool
    fallbacks: int


_CONVERGED = ProjectionOutcome.CONVERGED
_OUT_OF_ITERATIONS = ProjectionOutcome.OUT_OF_ITERATIONS
_FAILED = ProjectionOutcome.FAILED


def projection_fallbacks(projection: Projection) -> int:
    """The :class:`Fallback` flags of one projection."""
    if (projection.outcome <= _CONVERGED and not projection.released
            and not projection.beyond_limits):
        return 0
    flags = 0
    if projection.outcome == _FAILED:
        flags |= Fallback.PROJECTION_FAILED
    elif projection.outcome == _OUT_OF_ITERATIONS:
        flags |= Fallback.PROJECTION_UNCONVERGED
    if projection.released:
        flags |= Fallback.LIMITS_RELEASED
    if projection.beyond_limits:
        flags |= Fallback.JOINT_LIMIT
    return flags


def _with_contacts(loop: LoopState, contacts: ContactSet, context: LoopContext,
                   **changes) -> LoopState:
    return loop._replace(contacts=contacts, constraints=context.constraints(contacts), **changes)


# ------------------------------------------------------------------------------ the modes

#: How the legs' target velocities are made (the ``leg_rule`` of
#: :func:`~imitate_eval.qp_kernels.tick_target_velocity`).
LEGS_IMITATE, LEGS_FOR_TASKS, LEGS_HELD = 0, 1, 2


class Balanced(NamedTuple):
    """One tick's balancer step (a mode's ``balance``): the QP's solution, the configuration
    its velocity integrates to over one period, whether the COM's projection was outside the
    support polygon, and whether the velocity moved a sole chain."""

    solution: BalanceStep
    next_q: np.ndarray
    outside: bool
    moved_chain: bool


class _AssembledBalance:
    """A mode whose balancer step is assembled from its parts: the joints' targets and the
    mode's :meth:`tasks`, the contacts' constraints (:func:`~imitate_eval.balance.build_qp`),
    then solved (:func:`~imitate_eval.balance.solve_qp`)."""

    def balance(self, loop: LoopState, tick: Tick, context: LoopContext, legs: int
                ) -> Balanced:
        return assembled_balance(self, loop, tick, context, legs)


class _CompiledBalance(_AssembledBalance):
    """A mode with no task of its own (its ``tasks`` are none): its balancer step runs as one
    compiled tick (:func:`compiled_support_tick`), assembled where the mode has tasks after
    all (a subclass may add some) or the contacts' constraints are not those the kernel
    writes."""

    def balance(self, loop: LoopState, tick: Tick, context: LoopContext, legs: int
                ) -> Balanced:
        balanced = None if self.tasks(loop, tick, context) else compiled_support_tick(
            self, loop, tick, context, legs)
        return assembled_balance(self, loop, tick, context, legs) if balanced is None \
            else balanced


@dataclass(frozen=True)
class DoubleSupport(_CompiledBalance):
    """Both soles fixed; the robot imitates (its legs where the plan allows)."""

    name: ClassVar[str] = "double"
    legs: ClassVar[int] = LEGS_IMITATE
    arms_held: ClassVar[bool] = False

    def next(self, loop: LoopState, tick: Tick, context: LoopContext) -> LoopState:
        if tick.walk:
            return loop._replace(mode=WALKING, arm_hold=loop.q[7:].copy())
        if tick.stand_on is not None:
            return loop._replace(mode=ShiftingCom.towards(tick.stand_on, loop.contacts,
                                                          context))
        return loop

    def tasks(self, loop: LoopState, tick: Tick, context: LoopContext) -> tuple:
        return ()


@dataclass(frozen=True, eq=False)
class ShiftingCom(_AssembledBalance):
    """Double -> single (paper 4.2): both soles fixed, a COM task moves the COM towards the
    centre of the support foot; the other foot is released once the COM is there, or has
    stopped (joint limits) safely inside the support foot."""

    side: str
    goal_xy_m: np.ndarray
    foot_polygon: SupportPolygon
    previous_com_xy_m: tuple[float, float] = (math.inf, math.inf)

    name: ClassVar[str] = "switch"
    legs: ClassVar[int] = LEGS_FOR_TASKS
    arms_held: ClassVar[bool] = False

    @classmethod
    def towards(cls, side: str, contacts: ContactSet, context: LoopContext) -> ShiftingCom:
        anchor = contacts.anchor(side)
        kind = context.cfg.support_polygon
        goal = sole_corners_world(context.robot, side, kind, anchor).mean(axis=0)
        return cls(side, goal, support_polygon(context.robot, (side,), kind,
                                               poses={side: anchor}))

    def next(self, loop: LoopState, tick: Tick, context: LoopContext) -> LoopState:
        cfg = context.cfg
        com_xy = loop.kinematics.com_m[:2]
        if tick.walk or tick.stand_on != self.side:
            return loop._replace(mode=DOUBLE)
        polygon = self.foot_polygon
        if (math.dist(com_xy, self.goal_xy_m) <= cfg.com_shift_tolerance_m
                or (math.dist(com_xy, self.previous_com_xy_m) < SHIFT_STALL_M
                    and point_signed_distance(polygon.vertices_m, polygon.normals,
                                              polygon.offsets_m, com_xy[0], com_xy[1])
                    >= cfg.safety_margin_m + SHIFT_STALL_M)):
            # Over the support foot, or as far as the joint limits let it go while safely
            # inside the foot's polygon.
            contacts = context.contact_set({self.side: loop.contacts.anchor(self.side)})
            return _with_contacts(loop, contacts, context, mode=SingleSupport(self.side),
                                  leg_hold=loop.q[7:].copy())
        return loop._replace(mode=dataclasses.replace(self, previous_com_xy_m=com_xy))

    def tasks(self, loop: LoopState, tick: Tick, context: LoopContext) -> tuple:
        cfg = context.cfg
        return (ComVelocityTask(self.goal_xy_m, cfg.feedback_gain_per_s, cfg.com_shift_speed_m_s,
                                cfg.com_task_weight),)


@dataclass(frozen=True)
class SingleSupport(_CompiledBalance):
    """One sole fixed (``side``), the other leg free; the COM stays inside that foot."""

    side: str

    name: ClassVar[str] = "single"
    legs: ClassVar[int] = LEGS_IMITATE
    arms_held: ClassVar[bool] = False

    def next(self, loop: LoopState, tick: Tick, context: LoopContext) -> LoopState:
        if tick.walk or tick.stand_on != self.side:
            return loop._replace(mode=LevellingSwingFoot(self.side, tick.time_s))
        return loop

    def tasks(self, loop: LoopState, tick: Tick, context: LoopContext) -> tuple:
        return ()


class _Landing(_AssembledBalance):
    """Single -> double (paper 4.4), the part both phases share: the swing-sole task and the
    way back to single support when the same foot is asked for again."""

    side: str
    lowering: ClassVar[bool]
    name: ClassVar[str] = "switch"
    legs: ClassVar[int] = LEGS_FOR_TASKS
    arms_held: ClassVar[bool] = False

    @property
    def swing_side(self) -> str:
        return SIDES[1 - SIDES.index(self.side)]

    def back_to_single(self, tick: Tick) -> bool:
        return tick.stand_on == self.side and not tick.walk

    def tasks(self, loop: LoopState, tick: Tick, context: LoopContext) -> tuple:
        rotation_s, position_s = loop.contacts.anchor(self.side)
        home_xy = (position_s + rotation_s @ context.home_offset[self.swing_side])[:2]
        twist = _swing_twist(loop.kinematics.sole_pose(self.swing_side), home_xy,
                             self.lowering, context.cfg)
        return (SoleTwistTask(self.swing_side, twist, context.cfg.swing_task_weight),)


@dataclass(frozen=True)
class LevellingSwingFoot(_Landing):
    """The swing sole is turned level (its yaw kept) while it moves horizontally towards its
    place beside the support foot; once within ``landing_tilt_tolerance_rad`` of level it is
    lowered. After LANDING_ORIENT_TIMEOUT_S it is lowered anyway: a forced landing (counted)."""

    side: str
    started_s: float
    lowering: ClassVar[bool] = False

    def next(self, loop: LoopState, tick: Tick, context: LoopContext) -> LoopState:
        if self.back_to_single(tick):
            return loop._replace(mode=SingleSupport(self.side))
        rotation, _ = loop.kinematics.sole_pose(self.swing_side)
        if _tilt(rotation) <= context.cfg.landing_tilt_tolerance_rad:
            return loop._replace(mode=LoweringSwingFoot(self.side))
        if tick.time_s - self.started_s >= LANDING_ORIENT_TIMEOUT_S:
            return loop._replace(mode=LoweringSwingFoot(self.side, forced=True),
                                 fallbacks=loop.fallbacks | Fallback.FORCED_LANDING)
        return loop


@dataclass(frozen=True)
class LoweringSwingFoot(_Landing):
    """The swing sole is lowered at ``swing_lower_speed_m_s`` until it is LANDING_HEIGHT_TOL_M
    above the ground; it is then fixed, exactly level, on z = 0, where it came down."""

    side: str
    forced: bool = False
    lowering: ClassVar[bool] = True

    def next(self, loop: LoopState, tick: Tick, context: LoopContext) -> LoopState:
        if self.back_to_single(tick):
            return loop._replace(mode=SingleSupport(self.side))
        pose = loop.kinematics.sole_pose(self.swing_side)
        if pose[1][2] > LANDING_HEIGHT_TOL_M:
            return loop
        contacts = context.contact_set({self.side: loop.contacts.anchor(self.side),
                                        self.swing_side: _flat(pose)})
        projection = context.projector.project(loop.q, contacts)
        return _with_contacts(loop, contacts, context, mode=DOUBLE, q=projection.q,
                              kinematics=projection.kinematics,
                              leg_hold=projection.q[7:].copy(),
                              fallbacks=loop.fallbacks | projection_fallbacks(projection))


@dataclass(frozen=True)
class Walking(_CompiledBalance):
    """Double -> walking (paper 4.3): the arms hold the posture they had just before, the legs
    their targets; the planned steps move the whole robot (base and both sole anchors)
    kinematically. A walk asked on one foot starts after the landing and takes every step."""

    name: ClassVar[str] = "walking"
    legs: ClassVar[int] = LEGS_HELD
    arms_held: ClassVar[bool] = True

    def next(self, loop: LoopState, tick: Tick, context: LoopContext) -> LoopState:
        if not tick.walk and not walk_pending(loop.walk, context.walk_rows, tick.time_s):
            return loop._replace(mode=DOUBLE)
        return loop

    def tasks(self, loop: LoopState, tick: Tick, context: LoopContext) -> tuple:
        return ()


DOUBLE, WALKING = DoubleSupport(), Walking()


def transition(loop: LoopState, tick: Tick, context: LoopContext) -> LoopState:
    """The mode transitions of one tick (paper 4.2-4.4): at most one, decided by the current
    mode from the tick's request and the state's kinematics. Pure: ``loop`` is not changed."""
    return loop.mode.next(loop, tick, context)


def _swing_twist(pose, home_xy: np.ndarray, lowering: bool, cfg: BalanceConfig) -> np.ndarray:
    """Desired world twist ``(6,)`` of the swing sole while landing."""
    rotation, position = np.asarray(pose[0]), np.asarray(pose[1])
    gain, speed = cfg.feedback_gain_per_s, cfg.swing_lower_speed_m_s
    linear = np.zeros(3)
    linear[:2] = gain * (home_xy - position[:2])
    norm = float(np.linalg.norm(linear[:2]))
    if norm > speed:
        linear[:2] *= speed / norm
    if lowering:
        # Dead-beat when close: reach z = 0 in one period rather than only asymptotically.
        linear[2] = -min(speed, max(float(position[2]), 0.0) / cfg.dt_s)
    angular = gain * _rotation_error(rotation, _rot_z(_yaw(rotation)))
    norm = float(np.linalg.norm(angular))
    if norm > SWING_MAX_ANGULAR_SPEED:
        angular *= SWING_MAX_ANGULAR_SPEED / norm
    return np.concatenate([linear, angular])


# ------------------------------------------------------------------------------- one tick


class TickOutput(NamedTuple):
    """What one tick leaves for the recorder and the counters."""

    #: The configuration the QP was built at (after the tick's transition), its snapshot and
    #: the contacts then; v the step's velocity.
    q: np.ndarray
    kinematics: Kinematics
    contacts: ContactSet
    v: np.ndarray
    mode: str
    solution: BalanceStep
    com_outside: bool
    #: The step moved a sole chain (or left a drift): its frames need a projection.
    needs_projection: bool
    fallbacks: int


def _joint_target_velocity(loop: LoopState, tick: Tick, context: LoopContext, legs: int,
                           arms_held: bool) -> np.ndarray:
    """``(n_joints,)`` target velocity = d/dt target + gain (target - q), the legs by ``legs``
    (a ``LEGS_*`` rule) and the arms held with ``arms_held``."""
    target_velocity = np.empty(context.leg_mask.shape[0])
    tick_target_velocity(tick.target_rad, tick.target_rate, loop.q[7:],
                         context.cfg.feedback_gain_per_s, legs, arms_held, context.leg_mask,
                         loop.leg_hold, context.arm_mask, loop.arm_hold, target_velocity)
    return target_velocity


def assembled_balance(mode: ModeState, loop: LoopState, tick: Tick, context: LoopContext,
                      legs: int) -> Balanced:
    """The balancer step of ``mode`` from its parts: its tasks beside the joints' targets, the
    contacts' constraints, built (:func:`~imitate_eval.balance.build_qp`) and solved
    (:func:`~imitate_eval.balance.solve_qp`), then integrated over one period."""
    cfg, kinematics = context.cfg, loop.kinematics
    target_velocity = _joint_target_velocity(loop, tick, context, legs, mode.arms_held)
    tasks = imitation_tasks(target_velocity, cfg.base_weight, *mode.tasks(loop, tick, context))
    qp = build_qp(kinematics, tasks, loop.constraints)
    polygon = loop.contacts.polygon
    # Inside iff every half-plane holds (exact; the distance itself is computed at the end).
    outside = least_slack(polygon.normals, polygon.offsets_m, kinematics.com_m) < 0.0
    solution = solve_qp(qp, frame=tick.frame, time_s=tick.time_s, previous=loop.solution)
    return _integrated(loop.q, solution, outside, context)


def _integrated(q: np.ndarray, solution: BalanceStep, outside: bool, context: LoopContext
                ) -> Balanced:
    v, dt = solution.v, context.cfg.dt_s
    # Sole drift is second order in the chain's motion, ~(|v_chain| dt)^2 * leg length:
    # below 1e-14 m when |v_chain| dt < 1e-7; then only the kinematics are updated.
    moved_chain = largest_magnitude(v, context.chain) * dt > 1e-7
    next_q = np.empty_like(q)
    integrate_configuration(q, v, dt, next_q)
    return Balanced(solution, next_q, outside, moved_chain)


_NO_WORKING = np.zeros(0, dtype=np.int64)


class _SupportTickPlan(NamedTuple):
    """What :func:`compiled_support_tick` reads of a constraints tuple: its QP's layout, the
    parts, the first row of the held soles' Jacobians and the swinging sole (-1: none)."""

    layout: object
    contact_rows: SoleContacts
    limits: JointLimits
    com_rows: ComInPolygon
    first_row: int
    swing_side: int


def _support_tick_plan(constraints: tuple, nv: int, context: LoopContext
                       ) -> _SupportTickPlan | None:
    """The plan of a constraints tuple the kernel writes (the held soles, the joint limits,
    the ground under a swinging sole, the COM in the polygon, in that order, one period
    throughout), or None."""
    if len(constraints) == 3:
        (contact_rows, limits, com_rows), swing = constraints, None
    elif len(constraints) == 4:
        contact_rows, limits, swing, com_rows = constraints
        if not isinstance(swing, GroundClearance) or swing.dt_s != limits.dt_s:
            return None
    else:
        return None
    if not (isinstance(contact_rows, SoleContacts) and isinstance(limits, JointLimits)
            and isinstance(com_rows, ComInPolygon) and com_rows.dt_s == limits.dt_s
            == context.cfg.dt_s):
        return None
    layout = qp_layout(nv, context.joint_tasks, constraints)
    if layout.inverse_weights is None or layout.size != nv:
        return None
    return _SupportTickPlan(layout, contact_rows, limits, com_rows,
                            6 * SIDES.index(contact_rows.sides[0]),
                            -1 if swing is None else SIDES.index(swing.side))


#: The constraints of the last compiled tick and their plan: a state keeps its constraints
#: tuple until its contacts change, so the plan is made once per change (one reference swap:
#: safe across threads).
_LAST_SUPPORT_TICK_PLAN: tuple = ((), 0, None)


def compiled_support_tick(mode: ModeState, loop: LoopState, tick: Tick, context: LoopContext,
                          legs: int) -> Balanced | None:
    """The balancer step of a mode with no task of its own as one compiled tick
    (:func:`~imitate_eval.qp_kernels.support_tick`): the same QP as :func:`assembled_balance`
    builds from the imitation tasks and the soles' constraints, its first solve, the
    integration; only a solve that does not settle goes on in Python
    (:func:`~imitate_eval.balance.solve_qp`, from its restart). None where the constraints are
    not those the kernel writes (then the step is assembled)."""
    global _LAST_SUPPORT_TICK_PLAN
    constraints, kinematics = loop.constraints, loop.kinematics
    nv = kinematics.jacobians.shape[1]
    last, last_nv, plan = _LAST_SUPPORT_TICK_PLAN
    if constraints is not last or last_nv != nv:
        plan = _support_tick_plan(constraints, nv, context)
        _LAST_SUPPORT_TICK_PLAN = (constraints, nv, plan)
    if plan is None:
        return None
    layout, contact_rows, limits, com_rows, first_row, swing_side = plan
    cfg = context.cfg
    eq_rows, eq_rhs = contact_rows.rows(kinematics)
    polygon = com_rows.polygon
    n_eq = eq_rhs.shape[0]
    p = polygon.offsets_m.shape[0] + (swing_side >= 0)
    start = warm_start_of(n_eq, p, loop.solution)
    # The budgets and tolerances as solve_qp reads them (at the call).
    if start is None:
        lam_start, working_start, budget = np.zeros(n_eq), _NO_WORKING, \
            balance.RESTART_MAX_SOLVES
    else:
        (lam_start, working_start), budget = start, balance.DUAL_MAX_SOLVES
    linear, lower, upper, z, y = np.empty(nv), np.empty(nv), np.empty(nv), np.empty(nv), \
        np.empty(nv)
    ineq_rows, ineq_rhs = np.empty((p, nv)), np.empty(p)
    lam, working, next_q = np.empty(n_eq + p), np.empty(p, dtype=np.int64), np.empty_like(loop.q)
    code, n_working, solves, outside, moved_chain = support_tick(
        tick.target_rad, tick.target_rate, loop.q, cfg.feedback_gain_per_s, legs,
        mode.arms_held, context.leg_mask, loop.leg_hold, context.arm_mask, loop.arm_hold,
        context.joint_tasks[0].weight, kinematics.jacobians, kinematics.sole_placements,
        kinematics.com_m, first_row, swing_side, polygon.normals, polygon.offsets_m,
        com_rows.margin_m, cfg.dt_s, limits.upper_over_dt, limits.lower_over_dt,
        limits.velocity_limit_rad_s, layout.inverse_weights, eq_rhs, lam_start, working_start,
        budget, balance.EQUALITY_TOL, balance.FEASIBILITY_TOL, balance.MULTIPLIER_TOL,
        context.chain, linear, lower, upper, ineq_rows, ineq_rhs, z, y, lam, working, next_q)
    qp = BalanceQP(layout, linear, eq_rows, eq_rhs, ineq_rows, ineq_rhs, lower, upper)
    if code == DUAL_FAILED:
        solution = solve_qp(qp, frame=tick.frame, time_s=tick.time_s, previous=loop.solution)
        return _integrated(loop.q, solution, outside, context)
    return Balanced(structured_step(qp, code, z, y, lam, working, n_working, solves), next_q,
                    outside, moved_chain)


def step(loop: LoopState, tick: Tick, context: LoopContext) -> tuple[LoopState, TickOutput]:
    """One balancer tick: the mode transition, the QP of the mode's tasks and the contacts'
    constraints, its solution, the integration, the walk and the contact projection."""
    cfg = context.cfg
    loop = transition(loop, tick, context)
    mode = loop.mode
    q, kinematics = loop.q, loop.kinematics

    # The legs do only what the COM shift or the landing needs, or hold their pose (not
    # imitated, or walking), or follow the targets (which then become the pose held).
    legs = mode.legs
    if legs == LEGS_IMITATE and not tick.legs_free:
        legs = LEGS_HELD
    leg_hold = tick.target_rad if legs == LEGS_IMITATE else loop.leg_hold
    own_balance = getattr(mode, "balance", None)
    solution, next_q, outside, moved_chain = (
        assembled_balance(mode, loop, tick, context, legs) if own_balance is None
        else own_balance(loop, tick, context, legs))
    fallbacks = loop.fallbacks
    if solution.clarabel_status and solution.clarabel_status != "Solved":
        fallbacks |= Fallback.CLARABEL_NOT_SOLVED
    v = solution.v

    # Walk, hold the soles.
    contacts, constraints, walk, ground = loop.contacts, loop.constraints, loop.walk, loop.ground
    if isinstance(mode, Walking):       # the walk's ground motion
        walk, ground, moves = walk_advance(walk, context.walk_rows, tick.time_s, cfg.dt_s,
                                           ground)
        for rotation_z, translation in moves:
            next_q = _ground_move(next_q, rotation_z, translation)
            contacts = contacts.moved(rotation_z, translation)
        if moves:
            constraints = context.constraints(contacts)
    projection = context.projector.project(next_q, contacts, check=moved_chain,
                                           trigger=STEP_PROJECTION_TOL)
    fallbacks |= projection_fallbacks(projection)
    # A drift left below STEP_PROJECTION_TOL stays until the next correction.
    drifted = ((loop.drifted or moved_chain)
               and projection.outcome != _CONVERGED)
    output = TickOutput(q, kinematics, loop.contacts, v, mode.name, solution, outside,
                        moved_chain or loop.drifted, fallbacks)
    return LoopState(mode, projection.q, projection.kinematics, contacts, constraints, leg_hold,
                     loop.arm_hold, walk, ground, solution, drifted, 0), output


# ------------------------------------------------------------------------------ recording


class Recorder:
    """The per-frame outputs: what each tick with frames stores (its state and velocity), the
    counters of every tick, and the frames assembled after the loop (each frame: its tick's
    state moved on by the tick's velocity to the frame's time, then put back on that tick's
    contacts, which the velocity holds only to first order)."""

    def __init__(self, n_ticks: int, nq: int, nv: int, tick_has_frame: np.ndarray) -> None:
        self.tick_has_frame = tick_has_frame
        self.q = np.empty((n_ticks, nq))
        self.v = np.empty((n_ticks, nv))
        self.com = np.empty((n_ticks, 3))
        self.com_velocity = np.empty((n_ticks, 3))
        self.needs_projection = np.zeros(n_ticks, dtype=bool)
        self.mode = np.zeros(n_ticks, dtype=np.int8)
        self.contacts: list[ContactSet | None] = [None] * n_ticks
        self.fallbacks = np.zeros(n_ticks, dtype=np.int64)
        self.paths = dict.fromkeys(PATHS, 0)
        self.clarabel_statuses: dict[str, int] = {}
        self.outside_steps = 0
        self.solves = 0
        self._mode_index = {name: i for i, name in enumerate(MODES)}

    def add(self, k: int, output: TickOutput) -> None:
        solution = output.solution
        self.paths[solution.status] += 1
        self.solves += solution.solves
        if solution.clarabel_status and solution.clarabel_status != "Solved":
            status = solution.clarabel_status
            self.clarabel_statuses[status] = self.clarabel_statuses.get(status, 0) + 1
        self.outside_steps += output.com_outside
        self.fallbacks[k] = output.fallbacks
        if self.tick_has_frame[k]:
            self.q[k] = output.q
            self.v[k] = output.v
            self.com[k] = output.kinematics.com_m
            np.matmul(output.kinematics.com_jacobian, output.v, out=self.com_velocity[k])
            self.needs_projection[k] = output.needs_projection
            self.mode[k] = self._mode_index[output.mode]
            self.contacts[k] = output.contacts

    def frames(self, context: LoopContext, times: np.ndarray, tick_times: np.ndarray,
               frame_tick: np.ndarray, start_ground: np.ndarray, n_steps: int,
               elapsed_s: float) -> SimulationResult:
        """The :class:`SimulationResult` at the frame ``times`` (frame i recorded at tick
        ``frame_tick[i]``)."""
        robot = context.robot
        n = len(times)
        frame_tau = times - tick_times[frame_tick]
        out_com = self.com[frame_tick] + frame_tau[:, None] * self.com_velocity[frame_tick]
        frame_q, frame_v = self.q[frame_tick], self.v[frame_tick]
        needs = self.needs_projection[frame_tick]
        out_q = np.empty((n, robot.nq))
        projection_flags = np.zeros(n, dtype=np.int64)
        taus, needs = frame_tau.tolist(), needs.tolist()
        for i in range(n):
            # robot.integrate without its checks (the recorder's own float64 rows)
            integrate_configuration(frame_q[i], frame_v[i], taus[i], out_q[i])
            if needs[i]:
                projection = context.projector.project(out_q[i],
                                                       self.contacts[frame_tick[i]])
                out_q[i] = projection.q
                out_com[i] = projection.kinematics.com_m
                projection_flags[i] = projection_fallbacks(projection)
        # Each tick's fallbacks go to the first frame recorded at or after that tick.
        frame_fallbacks = projection_flags.copy()
        owner = np.minimum(np.searchsorted(frame_tick, np.arange(len(self.fallbacks))), n - 1)
        np.bitwise_or.at(frame_fallbacks, owner, self.fallbacks)
        mode_names = np.array(MODES, dtype=object)
        out_support = np.empty(n, dtype=object)
        # Exact signed distances (compiled, per frame: a walk makes a new polygon at every tick).
        out_margin = np.empty(n)
        com_x, com_y = out_com[:, 0].tolist(), out_com[:, 1].tolist()
        for i, tick in enumerate(frame_tick.tolist()):
            contacts = self.contacts[tick]
            polygon = contacts.polygon
            out_support[i] = "both" if len(contacts.sides) == 2 else contacts.sides[0]
            out_margin[i] = point_signed_distance(polygon.vertices_m, polygon.normals,
                                                  polygon.offsets_m, com_x[i], com_y[i])
        yaw = _base_yaw(out_q)
        c0, s0 = math.cos(start_ground[2]), math.sin(start_ground[2])
        dx, dy = out_q[:, 0] - start_ground[0], out_q[:, 1] - start_ground[1]
        return SimulationResult(
            time_s=times, q=out_q, joint_names=tuple(robot.joint_names),
            robot_rad=out_q[:, 7:].copy(),
            mode=mode_names[self.mode[frame_tick]], support=out_support, com_m=out_com,
            com_margin_m=out_margin, base_x_m=c0 * dx + s0 * dy, base_y_m=-s0 * dx + c0 * dy,
            base_yaw_rad=np.unwrap(yaw - start_ground[2]),
            com_outside_support_steps=self.outside_steps, n_steps=n_steps,
            clarabel_steps=self.paths["clarabel"], mean_step_us=elapsed_s / n_steps * 1e6,
            active_set_steps=self.paths["active_set"] + self.paths["cold_restart"],
            steps_by_path=dict(self.paths), qp_solves=self.solves,
            fallbacks=_count_fallbacks(self.fallbacks, projection_flags, self.clarabel_statuses),
            frame_fallbacks=frame_fallbacks)


def _count_fallbacks(tick_flags: np.ndarray, frame_projection_flags: np.ndarray,
                     clarabel_statuses: dict[str, int]) -> FallbackCounts:
    """Counts over the ticks' flags and the flags of the recorded frames' own projections."""
    def count(flag: Fallback) -> int:
        return int(np.count_nonzero(tick_flags & flag)
                   + np.count_nonzero(frame_projection_flags & flag))

    return FallbackCounts(count(Fallback.PROJECTION_FAILED),
                          count(Fallback.PROJECTION_UNCONVERGED),
                          count(Fallback.LIMITS_RELEASED), count(Fallback.JOINT_LIMIT),
                          count(Fallback.FORCED_LANDING), dict(sorted(clarabel_statuses.items())))


# --------------------------------------------------------------------------- the simulation


def _frame_times(frame_times: np.ndarray) -> np.ndarray:
    times = np.asarray(frame_times, dtype=float)
    if times.ndim != 1 or not np.all(np.isfinite(times)):
        raise SessionInputError("frame times must be a finite 1-D array")
    bad = np.flatnonzero(np.diff(times) <= 0)
    if len(bad):
        raise SessionInputError(f"frame times must increase strictly; row {bad[0] + 1} "
                                f"(t = {times[bad[0] + 1]:.6f} s) does not")
    return times


def _joint_groups(joint_names: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Boolean masks ``(n_joints,)`` of the leg joints and of the arm joints, by NAO names."""
    legs = np.array([any(k in name for k in ("Hip", "Knee", "Ankle")) for name in joint_names])
    arms = np.array([any(k in name for k in ("Shoulder", "Elbow", "Wrist", "Hand"))
                     for name in joint_names])
    return legs, arms


def _target_table(robot: Robot, mapping: MappingResult, initial_rad: np.ndarray,
                  n_frames: int) -> np.ndarray:
    """``(n, n_joints)`` targets in robot joint order: mapped where the mapping drives a joint,
    the initial posture elsewhere; a missing (NaN) target holds the last known one."""
    names = tuple(robot.joint_names)
    targets = np.tile(initial_rad, (n_frames, 1))
    target_rad = np.asarray(mapping.target_rad, dtype=float)
    if target_rad.shape[0] != n_frames:
        raise SessionInputError(f"mapping has {target_rad.shape[0]} frames, the plan {n_frames}")
    index = {name: j for j, name in enumerate(names)}
    for k, name in enumerate(mapping.joint_names):
        if name in index:
            targets[:, index[name]] = target_rad[:, k]
    # Forward-fill NaN column by column (the first known value stays the initial posture).
    missing = ~np.isfinite(targets)
    if missing.any():
        targets[0] = np.where(missing[0], initial_rad, targets[0])
        rows = np.where(~missing, np.arange(n_frames)[:, None], 0)
        np.maximum.accumulate(rows, axis=0, out=rows)
        targets = targets[rows, np.arange(len(names))]
    return np.clip(targets, robot.lower_rad, robot.upper_rad)


def _tick_targets(frame_times: np.ndarray, targets: np.ndarray, tick_times: np.ndarray):
    """Targets and their rates at the tick times: linear between frames (rate = the segment's
    slope; 0 after the last frame). Also the index of the latest frame at or before each tick."""
    n = len(frame_times)
    latest = np.clip(np.searchsorted(frame_times, tick_times, side="right") - 1, 0, n - 1)
    following = np.minimum(latest + 1, n - 1)
    span = frame_times[following] - frame_times[latest]
    has_span = span > 0
    alpha = np.where(has_span, (tick_times - frame_times[latest]) / np.where(has_span, span, 1),
                     0.0)
    delta = targets[following] - targets[latest]
    values = targets[latest] + alpha[:, None] * delta
    rates = np.where(has_span[:, None], delta / np.where(has_span, span, 1)[:, None], 0.0)
    return values, rates, latest


def _plan_arrays(plan: ModePlan, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    requested = np.asarray(plan.requested_support)
    leg_imitation = np.asarray(plan.leg_imitation, dtype=bool)
    walking = np.asarray(plan.walking, dtype=bool)
    for name, values in (("requested_support", requested), ("leg_imitation", leg_imitation),
                         ("walking", walking)):
        if len(values) != n:
            raise SessionInputError(f"plan.{name} has {len(values)} frames, expected {n}")
    unknown = set(np.unique(requested.astype(str))) - {"both", *SIDES}
    if unknown:
        raise SessionInputError(f"plan.requested_support has unknown values {sorted(unknown)}")
    return requested, leg_imitation, walking


@functools.cache
def _blas_controller():
    """The process's thread pools, found once: a search of the loaded libraries costs ~2 ms,
    which a 3-s session (batch) would pay again and again."""
    from threadpoolctl import ThreadpoolController

    return ThreadpoolController()


def _single_threaded_blas():
    """BLAS limited to one thread: the QP's matrices are tiny (tens of rows), and a threaded
    BLAS spends far longer waking its threads than multiplying them, worst on a busy machine."""
    try:
        controller = _blas_controller()
    except ImportError:  # pragma: no cover - threadpoolctl comes with scikit-learn
        return contextlib.nullcontext()
    return controller.limit(limits=1, user_api="blas")


@dataclass(frozen=True, eq=False)
class Prepared:
    """A simulation ready to run (:func:`prepare`): the constant context, the state at the
    start (standing on both feet in double support), every tick's inputs, and where the
    frames fall among the ticks (frame i is recorded at tick ``frame_tick[i]``)."""

    context: LoopContext
    start: LoopState
    ticks: list[Tick]
    tick_times: np.ndarray
    frame_times: np.ndarray
    frame_tick: np.ndarray
    #: ``(3,)`` the starting ground pose of the base (x, y, yaw): base_x/y/yaw's origin.
    start_ground: np.ndarray


def simulate(robot: Robot, mapping: MappingResult, plan: ModePlan, config: BalanceConfig, *,
             frame_times: np.ndarray, frame_numbers: np.ndarray | None = None
             ) -> SimulationResult:
    """Simulate the robot imitating ``mapping``'s targets under ``plan``'s modes.

    Args:
        robot: a loaded robot (:func:`imitate_eval.robot.load_robot`).
        mapping: the joint targets (``joint_names``, ``target_rad`` ``(n, k)``, clamped).
        plan: the modes asked for (``requested_support``, ``leg_imitation``, ``walking``
            ``(n,)`` and the walking ``steps`` table).
        config: the ``[balance]`` section of the configuration.
        frame_times: ``(n,)`` seconds of the frames (the session's ``time_s``).
        frame_numbers: ``(n,)`` the session's frame numbers, for error messages (default: the
            row numbers).

    Returns:
        A :class:`SimulationResult` sampled at the frame times. The robot starts standing on the
        ground (soles on z = 0) in ``robot.initial_joint_angles()`` (clipped to its limits).

    Raises:
        SolverError: a balancer QP could not be solved (names the frame and the time).
        SessionInputError: frame times or plan arrays that do not fit the mapping.
    """
    with _single_threaded_blas():
        prepared = prepare(robot, mapping, plan, config, frame_times=frame_times,
                           frame_numbers=frame_numbers)
        return _empty_result(robot) if prepared is None else run(prepared)


def prepare(robot: Robot, mapping: MappingResult, plan: ModePlan, config: BalanceConfig, *,
            frame_times: np.ndarray, frame_numbers: np.ndarray | None = None
            ) -> Prepared | None:
    """Everything :func:`run` needs (arguments as for :func:`simulate`); None for an empty
    session."""
    if not isinstance(config, BalanceConfig):
        raise TypeError(f"simulate takes the [balance] section (a BalanceConfig), got "
                        f"{type(config).__name__}: pass config.balance")
    times = _frame_times(frame_times)
    n = len(times)
    frame_numbers = np.arange(n) if frame_numbers is None else np.asarray(frame_numbers)
    if frame_numbers.shape != (n,):
        raise SessionInputError(f"frame_numbers has shape {frame_numbers.shape}, expected ({n},)")
    if n == 0:
        return None
    plan_arrays = _plan_arrays(plan, n)
    warm_up()    # compiled before the loop: no step's time includes a compilation
    standing = _standing_start(robot, config)
    targets = _target_table(robot, mapping, standing.initial_rad, n)
    ticks, tick_times, frame_tick = _ticks(times, targets, plan_arrays, frame_numbers,
                                           config.dt_s)
    context = dataclasses.replace(standing.context, walk_rows=_walk_rows(plan.steps))
    return Prepared(context, standing.loop, ticks, tick_times, times, frame_tick,
                    standing.start_ground.copy())


class _StandingStart(NamedTuple):
    """The start of every simulation of one robot with one ``[balance]`` section: the
    initial posture (clipped), the loop's context without a walk plan, the first state and
    its ground pose."""

    initial_rad: np.ndarray
    context: LoopContext
    loop: LoopState
    start_ground: np.ndarray


@functools.lru_cache(maxsize=8)
def _standing_start(robot: Robot, config: BalanceConfig) -> _StandingStart:
    """The robot standing on both feet, exactly on the ground, in double support; made once per
    robot and configuration (a batch simulates thousands of sessions from the same start, and
    making it costs some 4 ms). Nothing of it is written later: the loop makes new states and
    arrays at every tick, and the evaluator's and projector's buffers are scratch space."""
    lower = np.asarray(robot.lower_rad, dtype=float)
    upper = np.asarray(robot.upper_rad, dtype=float)
    initial = np.clip(np.asarray(robot.initial_joint_angles(), dtype=float), lower, upper)
    evaluator = KinematicsEvaluator(robot)
    projector = ContactProjector(robot, evaluator, config.base_weight)
    q = _standing_configuration(robot, evaluator, initial)
    standing = evaluator.at(q)
    contacts = ContactSet.of(robot, config.support_polygon,
                             {side: _flat(standing.sole_pose(side)) for side in SIDES})
    context = _loop_context(robot, config, None, evaluator, projector, contacts)
    start = projector.project(q, contacts)
    base_rotation, base_position = _base_pose(start.q)
    start_ground = np.array([base_position[0], base_position[1], _yaw(base_rotation)])
    loop = LoopState(DOUBLE, start.q, start.kinematics, contacts, context.constraints(contacts),
                     initial.copy(), initial.copy(), WalkProgress(),
                     tuple(start_ground.tolist()), None, False, 0)
    return _StandingStart(initial, context, loop, start_ground)


def run(prepared: Prepared) -> SimulationResult:
    """The loop: :func:`step` at every tick, its outputs to the :class:`Recorder`, the frames
    assembled at the end."""
    robot = prepared.context.robot
    n_ticks = len(prepared.ticks)
    has_frame = np.zeros(n_ticks, dtype=bool)
    has_frame[prepared.frame_tick] = True
    recorder = Recorder(n_ticks, robot.nq, robot.nv, has_frame)
    loop, context = prepared.start, prepared.context
    elapsed = 0.0
    clock = time.perf_counter
    for k, tick in enumerate(prepared.ticks):
        started = clock()
        loop, output = step(loop, tick, context)
        recorder.add(k, output)
        elapsed += clock() - started
    return recorder.frames(context, prepared.frame_times, prepared.tick_times,
                           prepared.frame_tick, prepared.start_ground, n_ticks, elapsed)


def _loop_context(robot: Robot, cfg: BalanceConfig, plan: ModePlan | None,
                  evaluator: KinematicsEvaluator, projector: ContactProjector,
                  anchors: ContactSet) -> LoopContext:
    names = tuple(robot.joint_names)
    legs, arms = _joint_groups(names)
    chain = np.zeros(6 + len(names), dtype=bool)
    snapshot = evaluator.at(robot.configuration(robot.initial_joint_angles()))
    chain |= np.abs(snapshot.jacobians[:12]).max(axis=0) > 0
    chain[:6] = True
    home_offset = {}
    for side in SIDES:
        other = SIDES[1 - SIDES.index(side)]
        rotation_s, position_s = anchors.anchor(side)
        home_offset[other] = rotation_s.T @ (anchors.anchor(other)[1] - position_s)
    return LoopContext(
        robot=robot, cfg=cfg, evaluator=evaluator, projector=projector,
        joint_limits=JointLimits.of(robot, cfg.dt_s),
        leg_mask=legs, arm_mask=arms, chain=np.flatnonzero(chain), home_offset=home_offset,
        walk_rows=_walk_rows(None if plan is None else plan.steps),
        joint_tasks=imitation_tasks(np.zeros(len(names)), cfg.base_weight))


def _ticks(times: np.ndarray, targets: np.ndarray, plan_arrays, frame_numbers: np.ndarray,
           dt: float) -> tuple[list[Tick], np.ndarray, np.ndarray]:
    """The ticks' inputs, their times, and the tick at which each frame is recorded (the first
    whose period reaches past it; the last tick takes any frames left)."""
    requested, leg_imitation, walking = plan_arrays
    n_ticks = int(math.floor((times[-1] - times[0]) / dt + 1e-9)) + 1
    tick_times = times[0] + dt * np.arange(n_ticks)
    values, rates, latest = _tick_targets(times, targets, tick_times)
    frame_tick = np.minimum(np.searchsorted(tick_times + dt, times, side="right"), n_ticks - 1)
    stand_on = np.where(requested == "both", None, requested)[latest].tolist()
    ticks = [Tick(*row) for row in zip(
        tick_times.tolist(), stand_on, walking[latest].tolist(), leg_imitation[latest].tolist(),
        values, rates, frame_numbers[latest].tolist(), strict=True)]
    return ticks, tick_times, frame_tick


def _empty_result(robot: Robot) -> SimulationResult:
    empty = np.zeros(0)
    return SimulationResult(empty, np.zeros((0, robot.nq)), tuple(robot.joint_names),
                            np.zeros((0, robot.n_joints)), np.array([], dtype=object),
                            np.array([], dtype=object), np.zeros((0, 3)), empty, empty, empty,
                            empty, 0, 0, 0, 0.0, steps_by_path=dict.fromkeys(PATHS, 0))


def _standing_configuration(robot: Robot, evaluator: KinematicsEvaluator,
                            angles_rad: np.ndarray) -> np.ndarray:
    """The robot in ``angles_rad`` with its soles on z = 0, their midpoint at the origin."""
    q = np.asarray(robot.configuration(angles_rad, np.zeros(3), np.eye(3)))
    snapshot = evaluator.at(q)
    soles = np.array([snapshot.sole_pose(side)[1] for side in SIDES])
    return np.asarray(robot.configuration(angles_rad, -soles.mean(axis=0), np.eye(3)))


__all__ = ["MODES", "Fallback", "FallbackCounts", "FALLBACK_COLUMNS", "SimulationResult",
           "simulate", "prepare", "run", "Prepared", "step", "transition", "LoopState",
           "LoopContext", "Tick", "TickOutput", "Recorder", "DoubleSupport", "ShiftingCom",
           "SingleSupport", "LevellingSwingFoot", "LoweringSwingFoot", "Walking"]
