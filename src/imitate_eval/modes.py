"""Mode switching: the filter strategy (paper Section 4) and locomotion mapping (Section 3.5).

A pure stage: from a :class:`~imitate_eval.session.Session` and a
:class:`~imitate_eval.config.Config` it plans, frame by frame, which support the robot is asked
for (both feet, or standing on one), where the filters forbid imitating the legs, and which walks
the robot executes. The simulation consumes the resulting :class:`ModePlan`.

Geometry and sign conventions
-----------------------------
* The session's points are in the levelled camera frame of :mod:`imitate_eval.floor` (the
  pipeline levels them first): right-handed, +y the floor's upward normal, y the height above
  the floor, x-z the horizontal plane of the paper's 3.5. For a level sensor (``[floor] source =
  "camera"``, the paper's assumption) this is Kinect camera space itself: +x to the sensor's
  left, +y up, +z away from the sensor.
* Which foot is higher (``[modes] lift_points``): by default a foot is higher than the other by
  the smaller of its ankle's and its foot point's height differences, and only where both agree
  on the side (``"ankle_and_foot"``): a lift raises both, while a jitter of several centimetres
  on one tracked joint (it happens) or standing on tip-toe (heel up, toes down) raises one.
  Where one of the four points is missing there is no evidence. ``"lowest"`` compares the
  lower of each foot's two points (ankle minus ankle where a foot point is missing).
* Only points the Kinect tracked give evidence for lifts, walks and the leg filters (``[modes]
  evidence``): an inferred leg, as in close-range captures, is a guess.
* A foot's horizontal position is its ankle's (x, z); where an ankle is missing at either end of
  a displacement, the foot point's.
* Walk commands are in the robot's base frame at the start of the walk, NAO's convention:
  x forward, y to the LEFT, z up, yaw counter-clockwise seen from above. The paper's base frame
  says "y rightward" (3.5), but its printed eqs. (30)-(33) give +dy for a displacement towards the
  demonstrator's left (the pi - ... in eq. 30 turns the hip vector, which points right, round):
  the value the formulas compute is already NAO's y. Stepping to the demonstrator's own left gives
  dy > 0 and turning counter-clockwise (to his left) gives dyaw > 0, wherever the camera stands.

Loops (paper 3.1)
-----------------
Rows are grouped into motion loops of ``loops.motion_loop_frames`` consecutive frames, and motion
loops into locomotion loops of ``loops.locomotion_loop_motion_loops``. As in the paper, a motion
loop processes the data of one frame, its first: every decision of the loop is taken on that
frame and holds for the whole loop. A loop whose first frame lacks a needed point gives no
evidence and changes nothing (counters and filters hold). Every frame keeps its row in the plan.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pandas as pd

from .config import Config, GaitConfig
from .session import Session
from .skeleton import JOINT_INDEX, TrackingState

__all__ = [
    "SUPPORTS", "WALK_COMMAND_COLUMNS", "STEP_COLUMNS", "ModePlan", "plan_modes",
    "body_rotation", "displacement", "plan_gait", "foot_height_diff",
]

#: The values of :attr:`ModePlan.requested_support`: both feet, standing on the left foot (right
#: foot lifted), standing on the right foot (left foot lifted).
SUPPORTS: tuple[str, str, str] = ("both", "left", "right")
_BOTH, _LEFT, _RIGHT = 0, 1, 2
_NO_CANDIDATE = -1

WALK_COMMAND_COLUMNS: tuple[str, ...] = (
    "frame", "time_s", "dx_m", "dy_m", "dyaw_rad", "n_steps", "duration_s")
STEP_COLUMNS: tuple[str, ...] = (
    "walk", "start_time_s", "end_time_s", "dx_m", "dy_m", "dyaw_rad")

_SPINE_BASE = JOINT_INDEX["SpineBase"]
_HIPS = [JOINT_INDEX["HipLeft"], JOINT_INDEX["HipRight"]]
_ANKLES = [JOINT_INDEX["AnkleLeft"], JOINT_INDEX["AnkleRight"]]
_FEET = [JOINT_INDEX["FootLeft"], JOINT_INDEX["FootRight"]]
_X, _Y, _Z = 0, 1, 2

#: Fraction of a gait limit below which a remainder is not worth a step (float round-off).
_STEP_ROUNDING = 1e-9


@dataclass(frozen=True)
class ModePlan:
    """What the mode-switch stage asks of the simulation, one entry per input frame.

    Attributes:
        motion_loop: ``(n,)`` int, motion loop index of each frame (``config.loops``).
        locomotion_loop_start: ``(n,)`` bool, first frame of each locomotion loop.
        foot_height_diff_m: ``(n,)`` float metres, left foot height minus right foot height
            (camera +y; NaN where the feet are not seen), per frame.
        requested_support: ``(n,)`` str, ``"both"``, ``"left"`` (standing on the LEFT foot, the
            right one lifted) or ``"right"``, after the consecutive-loop rule (paper 4.2, 4.4);
            ``"both"`` while walking.
        leg_imitation: ``(n,)`` bool, False where the filters forbid imitating the legs (h0' of
            4.2 and d0' of 4.3, in double support) and while walking; the simulation then holds
            the legs' previous targets.
        walking: ``(n,)`` bool, the robot is executing a walk in this frame (from the walk's first
            frame for its planned duration); the arms keep the posture they had before.
        walk_commands: one row per walk started (:data:`WALK_COMMAND_COLUMNS`): ``frame`` (the
            session's frame number), ``time_s`` (start), ``dx_m``, ``dy_m``, ``dyaw_rad`` (target
            pose in the robot's base frame at the start: x forward, y left, yaw counter-clockwise),
            ``n_steps``, ``duration_s``.
        steps: the planned steps of every walk (:data:`STEP_COLUMNS`): ``walk`` (row of
            ``walk_commands``), ``start_time_s``, ``end_time_s`` (session time), ``dx_m``,
            ``dy_m``, ``dyaw_rad`` (the base's motion during the step, in the base frame at the
            step's start; see :func:`plan_gait`).
    """

    motion_loop: np.ndarray
    locomotion_loop_start: np.ndarray
    foot_height_diff_m: np.ndarray
    requested_support: np.ndarray
    leg_imitation: np.ndarray
    walking: np.ndarray
    walk_commands: pd.DataFrame
    steps: pd.DataFrame


# --------------------------------------------------------------------------- geometry


def _horizontal(vectors_camera_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The (x, z) components of ``(..., 3)`` camera-space vectors: their projection on x-z."""
    return vectors_camera_m[..., _X], vectors_camera_m[..., _Z]


def body_rotation(hips_prev_m: np.ndarray, hips_cur_m: np.ndarray) -> float | np.ndarray:
    """Signed turn of the demonstrator's body between two locomotion loops (eqs. 24-27).

    Args:
        hips_prev_m, hips_cur_m: ``(..., 2, 3)`` camera metres, rows HipLeft and HipRight (paper
            points 17 and 21), at the previous and the current locomotion loop.

    Returns:
        omega in radians, ``(...)`` (a float for a single pair), in (-pi, pi]: positive when the
        demonstrator turned counter-clockwise seen from above (to his left). NaN where a hip is
        missing or the projected hip vector vanishes.

    The hip vectors V17-21 are projected on the horizontal x-z plane. Eq. (24) gives |omega| as
    the angle between them; eqs. (25)-(27) take its sign from the side of N_pLT = V_up x V'_p17-21
    (the previous forward direction) on which V'_c17-21 falls. That is the signed angle from
    V'_p to V'_c about V_up, computed here as atan2(V_up . (V'_p x V'_c), V'_p . V'_c), which
    keeps its precision near zero where arccos does not.
    """
    hips_prev_m = np.asarray(hips_prev_m, dtype=np.float64)
    hips_cur_m = np.asarray(hips_cur_m, dtype=np.float64)
    px, pz = _horizontal(hips_prev_m[..., 1, :] - hips_prev_m[..., 0, :])
    cx, cz = _horizontal(hips_cur_m[..., 1, :] - hips_cur_m[..., 0, :])
    # y component of (p x c) for horizontal p = (px, 0, pz), c = (cx, 0, cz).
    up_component = pz * cx - px * cz
    omega = np.arctan2(up_component, px * cx + pz * cz)
    degenerate = (np.hypot(px, pz) == 0.0) | (np.hypot(cx, cz) == 0.0)
    omega = np.where(degenerate, np.nan, omega)
    return float(omega) if omega.ndim == 0 else omega


def displacement(points_prev_m: np.ndarray, points_cur_m: np.ndarray
                 ) -> tuple[float | np.ndarray, float | np.ndarray]:
    """Displacement of the demonstrator between two locomotion loops (eqs. 28-33).

    Args:
        points_prev_m, points_cur_m: ``(..., 25, 3)`` camera metres, SDK order, at the previous and
            the current locomotion loop.

    Returns:
        ``(dx_m, dy_m)``: the horizontal displacement of SpineBase (paper point 0) expressed in
        the demonstrator's base frame at the previous loop, x forward and y to HIS LEFT (NAO's
        convention), metres; floats for one pair, ``(...)`` arrays otherwise; NaN where a needed
        point is missing.

    Eq. (28) gives the length of the projected displacement V'_p-c, eqs. (29)-(31) its angle phi
    against the previous hip vector V'_p17-21 and forward direction N'_pLT, eqs. (32)-(33)
    dx = |V'| sin(phi), dy = |V'| cos(phi). These equal the projections of V'_p-c on the unit
    forward vector N'_pLT / |N'_pLT| and on the unit vector from HipRight to HipLeft, which is
    how they are computed here (no arccos, no case split).
    """
    points_prev_m = np.asarray(points_prev_m, dtype=np.float64)
    points_cur_m = np.asarray(points_cur_m, dtype=np.float64)
    rx, rz = _horizontal(points_prev_m[..., _HIPS[1], :] - points_prev_m[..., _HIPS[0], :])
    vx, vz = _horizontal(points_cur_m[..., _SPINE_BASE, :] - points_prev_m[..., _SPINE_BASE, :])
    width = np.hypot(rx, rz)
    with np.errstate(invalid="ignore", divide="ignore"):
        # forward = V_up x right = (rz, 0, -rx); left = -right (unit vectors after / width).
        dx = np.where(width > 0.0, (vx * rz - vz * rx) / width, np.nan)
        dy = np.where(width > 0.0, -(vx * rx + vz * rz) / width, np.nan)
    if dx.ndim == 0:
        return float(dx), float(dy)
    return dx, dy


def foot_height_diff(points_m: np.ndarray, rule: str = "ankle_and_foot") -> np.ndarray:
    """How much higher the left foot is than the right one, ``(...)`` metres (+y is up).

    Args:
        points_m: ``(..., 25, 3)`` levelled metres, NaN where a point is not usable.
        rule: ``"ankle_and_foot"``: ankle minus ankle and foot point minus foot point must agree
            in sign, and the smaller of the two is the difference (0 where they disagree, NaN
            where a point is missing); ``"lowest"``: the lower of each foot's ankle and foot
            points, left minus right (ankles alone where a foot point is missing; NaN where an
            ankle is missing too).
    """
    points_m = np.asarray(points_m, dtype=np.float64)
    ankle_y = points_m[..., _ANKLES, _Y]
    foot_y = points_m[..., _FEET, _Y]
    ankle_diff = ankle_y[..., 0] - ankle_y[..., 1]
    if rule == "ankle_and_foot":
        foot_diff = foot_y[..., 0] - foot_y[..., 1]
        agree = np.sign(ankle_diff) == np.sign(foot_diff)
        smaller = np.sign(ankle_diff) * np.minimum(np.abs(ankle_diff), np.abs(foot_diff))
        seen = np.isfinite(ankle_diff) & np.isfinite(foot_diff)
        return np.where(seen, np.where(agree, smaller, 0.0), np.nan)
    if rule != "lowest":
        raise ValueError(f"unknown lift rule {rule!r} (known: ankle_and_foot, lowest)")
    lowest_y = np.minimum(ankle_y, foot_y)  # NaN where either is NaN
    lowest_diff = lowest_y[..., 0] - lowest_y[..., 1]
    return np.where(np.isfinite(lowest_diff), lowest_diff, ankle_diff)


def _foot_horizontal_displacement(points_prev_m: np.ndarray, points_cur_m: np.ndarray
                                  ) -> np.ndarray:
    """``(..., 2)`` metres: horizontal distance each foot (left, right) moved; NaN if unknown."""
    def moved(joints: list[int]) -> np.ndarray:
        dx, dz = _horizontal(points_cur_m[..., joints, :] - points_prev_m[..., joints, :])
        return np.hypot(dx, dz)

    by_ankle = moved(_ANKLES)
    return np.where(np.isfinite(by_ankle), by_ankle, moved(_FEET))


# --------------------------------------------------------------------------- gait


def plan_gait(dx_m: float, dy_m: float, dyaw_rad: float, gait: GaitConfig) -> pd.DataFrame:
    """Split a walk command into preset-gait steps within the gait limits.

    Args:
        dx_m, dy_m, dyaw_rad: target pose in the robot's base frame at the start (x forward,
            y left, yaw counter-clockwise), as in :class:`ModePlan`.
        gait: the step limits and the duration of one step.

    Returns:
        One row per step, in order: ``start_time_s``, ``end_time_s`` (from the start of the walk),
        ``dx_m``, ``dy_m``, ``dyaw_rad``: the base's motion during the step, in the base frame at
        the step's start. Two preset gaits run one after the other: first a straight gait of equal
        steps covering (dx, dy), as few as keep every step inside the ellipse
        (dx/max_step_x)^2 + (dy/max_step_y)^2 <= 1; then a turn on the spot of equal steps of at
        most ``max_step_yaw_rad``. Translating before turning makes each translation step's
        own frame the start frame, so the steps add up to the command exactly (up to float
        round-off; a remainder below 1e-9 of a limit is dropped). Empty for a zero command.
    """
    command = np.array([dx_m, dy_m, dyaw_rad], dtype=np.float64)
    if not np.isfinite(command).all():
        raise ValueError(f"walk command must be finite, got dx={dx_m}, dy={dy_m}, "
                         f"dyaw={dyaw_rad}")
    reach = math.hypot(dx_m / gait.max_step_x_m, dy_m / gait.max_step_y_m)
    n_translate = max(0, math.ceil(reach - _STEP_ROUNDING))
    n_turn = max(0, math.ceil(abs(dyaw_rad) / gait.max_step_yaw_rad - _STEP_ROUNDING))
    n = n_translate + n_turn
    step_motion = np.zeros((n, 3))
    if n_translate:
        step_motion[:n_translate, :2] = (dx_m / n_translate, dy_m / n_translate)
    if n_turn:
        step_motion[n_translate:, 2] = dyaw_rad / n_turn
    start_s = np.arange(n) * gait.step_duration_s
    return pd.DataFrame({
        "start_time_s": start_s, "end_time_s": start_s + gait.step_duration_s,
        "dx_m": step_motion[:, 0], "dy_m": step_motion[:, 1], "dyaw_rad": step_motion[:, 2],
    })


# --------------------------------------------------------------------------- planning


def _usable_points(session: Session, config: Config) -> np.ndarray:
    """``(n, 25, 3)`` points with NaN where the session gives no evidence for a joint."""
    usable = session.tracked
    if config.mapping.inferred_policy == "hold" or config.modes.evidence == "tracked":
        usable = usable & (session.joint_state != TrackingState.INFERRED)
    return np.where(usable[..., None], session.points_m, np.nan)


def _displacement_since_last_seen(loop_points_m: np.ndarray) -> np.ndarray:
    """``(n_loops, 2)`` metres each foot moved since the last earlier loop that saw it; NaN if none.

    Done separately for ankle and foot points (never mixing the two), ankle preferred.
    """
    n_loops = len(loop_points_m)
    loops = np.arange(n_loops)

    def moved(joints: list[int]) -> np.ndarray:
        xz = loop_points_m[:, joints][..., [_X, _Z]]  # (n_loops, 2 sides, 2)
        seen = np.isfinite(xz).all(axis=2)
        last_seen = np.maximum.accumulate(np.where(seen, loops[:, None], -1), axis=0)
        previous = np.full_like(last_seen, -1)
        previous[1:] = last_seen[:-1]
        before = xz[np.maximum(previous, 0), [0, 1]]
        distance = np.linalg.norm(xz - before, axis=2)
        return np.where(previous >= 0, distance, np.nan)

    by_ankle = moved(_ANKLES)
    return np.where(np.isfinite(by_ankle), by_ankle, moved(_FEET))


def _walk_command(reference_m: np.ndarray, current_m: np.ndarray, config: Config
                  ) -> tuple[float, float, float] | None:
    """The walk (dx, dy, dyaw) the paper's 3.5/4.3 rules ask for, or None without evidence.

    Both feet displaced by at least d0 ask for the displacement; a body turn of at least omega0
    asks for the turn. ``(0, 0, 0)`` means: seen, nothing to do.
    """
    feet_moved_m = _foot_horizontal_displacement(reference_m, current_m)
    omega = body_rotation(reference_m[_HIPS], current_m[_HIPS])
    dx, dy = displacement(reference_m, current_m)
    if not (np.isfinite(feet_moved_m).all() and np.isfinite([omega, dx, dy]).all()):
        return None
    modes = config.modes
    # Both feet: one foot reaching out must not start a walk (4.3).
    translate = bool(feet_moved_m.min() >= modes.d0_m)
    turn = abs(omega) >= modes.omega0_rad
    if turn and modes.turn_rule == "hips_and_feet":
        # The lower body must turn too: the ankle line (foot points where an ankle is missing)
        # turns the same way by a part of omega0. Twisting the hips on planted feet does not.
        feet_omega = body_rotation(reference_m[_ANKLES], current_m[_ANKLES])
        if not np.isfinite(feet_omega):
            feet_omega = body_rotation(reference_m[_FEET], current_m[_FEET])
        turn = bool(np.isfinite(feet_omega) and feet_omega * omega > 0
                    and abs(feet_omega) >= modes.turn_feet_fraction * modes.omega0_rad)
    # "+ 0.0" turns a computed -0.0 into 0.0 in the tables.
    return (dx + 0.0 if translate else 0.0, dy + 0.0 if translate else 0.0,
            omega + 0.0 if turn else 0.0)


def _walk_plan(reference_m: np.ndarray, current_m: np.ndarray, config: Config
               ) -> tuple[tuple[float, float, float], pd.DataFrame] | None:
    """The walk command and its steps (times from the walk's start), or None if no walk."""
    command = _walk_command(reference_m, current_m, config)
    if command is None:
        return None
    steps = plan_gait(*command, config.gait)
    return (command, steps) if len(steps) else None


def _has_walk_evidence(points_m: np.ndarray) -> bool:
    needed = [_SPINE_BASE, *_HIPS]
    if not np.isfinite(points_m[needed]).all():
        return False
    feet_seen = (np.isfinite(points_m[_ANKLES]).all(axis=1)
                 | np.isfinite(points_m[_FEET]).all(axis=1))
    return bool(feet_seen.all())


def plan_modes(session: Session, config: Config) -> ModePlan:
    """Plan support requests, the leg-imitation filters and walks for every frame.

    The rules (paper 4.2-4.4, 3.5), evaluated once per motion loop on its first frame:

    * double -> single: one foot at least ``h0_m`` above the other in ``consecutive_loops``
      consecutive loops (the same foot each time); the request changes in the loop that
      completes the run. Single -> double: the lifted foot less than ``h0_release_m`` (at most
      ``h0_m``; the paper: ``h0_m``) above the other in
      as many consecutive loops. A shorter run (a leaping error) switches nothing.
    * leg imitation in double support only where the height difference exceeds ``h0_prime_m``
      and neither foot moved horizontally more than ``d0_prime_m`` since the previous loop that
      saw it; always in single support (the lifted leg is what is imitated); never while walking.
    * walking: at the first loop of each locomotion loop, in double support and not already
      walking, the demonstrator is compared with the reference: his pose at the start of the last
      walk (at first, at the first evaluated locomotion-loop start). Both feet displaced at
      least ``d0_m`` ask for the SpineBase displacement
      (eqs. 28-33), a body turn of at least ``omega0_rad`` for the turn (eqs. 24-27). The walk
      starts in that loop's first frame and lasts its planned steps (:func:`plan_gait`); the
      consecutive-loop counts restart after it. The paper compares adjacent locomotion loops;
      a fixed reference instead adds up slow movement, and a walk made while the robot walks
      or stands on one foot is caught up afterwards.

    Args:
        session: the recorded demonstration (points in camera metres, NaN where missing).
        config: thresholds (``modes``), loop lengths (``loops``) and gaits (``gait``).

    Returns:
        The :class:`ModePlan`, one entry per input frame, in input order.
    """
    n = session.n_frames
    frames_per_loop = config.loops.motion_loop_frames
    loops_per_locomotion = config.loops.locomotion_loop_motion_loops
    modes = config.modes

    points_m = _usable_points(session, config)
    diff_m = foot_height_diff(points_m, modes.lift_points)
    release_m = min(modes.h0_release_m, modes.h0_m)
    motion_loop = np.arange(n, dtype=np.int64) // frames_per_loop
    loop_rows = np.arange(0, n, frames_per_loop)
    n_loops = len(loop_rows)
    loop_points_m = points_m[loop_rows]
    loop_diff_m = diff_m[loop_rows]
    loop_time_s = session.time_s[loop_rows]
    # Whether a foot moved farther than d0' since the loop that last saw it: an unknown
    # displacement (foot never seen before) forbids nothing.
    loop_moved_too_far = (np.nan_to_num(_displacement_since_last_seen(loop_points_m)).max(
        axis=1) > modes.d0_prime_m).tolist()
    loop_is_locomotion_start = np.arange(n_loops) % loops_per_locomotion == 0
    # The loop below runs on Python floats and bools (the same comparisons; no numpy scalars).
    loop_diffs_m = loop_diff_m.tolist()
    loop_times_s = loop_time_s.tolist()

    loop_support = np.full(n_loops, _BOTH, dtype=np.int8)
    loop_leg = np.zeros(n_loops, dtype=bool)
    commands: list[tuple] = []
    step_tables: list[pd.DataFrame] = []

    support, leg = _BOTH, False
    # The support the current run of consecutive loops asks for, and the run's length.
    candidate, count = _NO_CANDIDATE, 0
    walk_end_s = -math.inf
    reference = -1  # loop index of the last evaluated locomotion-loop start
    for loop in range(n_loops):
        if loop_times_s[loop] < walk_end_s:
            loop_support[loop], loop_leg[loop] = _BOTH, False
            candidate, count = _NO_CANDIDATE, 0
            continue
        d = loop_diffs_m[loop]
        if math.isfinite(d):
            if support == _BOTH:
                # Left foot higher -> stand on the right foot, and vice versa.
                asked = _RIGHT if d >= modes.h0_m else _LEFT if d <= -modes.h0_m else _BOTH
            else:
                lifted_m = d if support == _RIGHT else -d
                asked = _BOTH if lifted_m < release_m else support
            if asked == support:
                candidate, count = _NO_CANDIDATE, 0
            elif asked == candidate:
                count += 1
            else:
                candidate, count = asked, 1
            if count >= modes.consecutive_loops:
                support, candidate, count = asked, _NO_CANDIDATE, 0

        started = False
        if (support == _BOTH and loop_is_locomotion_start[loop]
                and _has_walk_evidence(loop_points_m[loop])):
            walk = (_walk_plan(loop_points_m[reference], loop_points_m[loop], config)
                    if reference >= 0 else None)
            # The reference moves only when the robot walks: movement below d0 or omega0 in one
            # locomotion loop adds up over the next ones instead of being forgotten, so the
            # robot ends where the demonstrator went (within the gait's quantisation).
            if reference < 0 or walk is not None:
                reference = loop
            if walk is not None:
                command, walk_steps = walk
                start_s = float(session.time_s[loop_rows[loop]])
                duration_s = len(walk_steps) * config.gait.step_duration_s
                commands.append((int(session.frame[loop_rows[loop]]), start_s, *command,
                                 len(walk_steps), duration_s))
                step_tables.append(walk_steps.assign(
                    walk=len(commands) - 1, start_time_s=walk_steps["start_time_s"] + start_s,
                    end_time_s=walk_steps["end_time_s"] + start_s))
                walk_end_s = start_s + duration_s
                candidate, count = _NO_CANDIDATE, 0
                started = True

        if started:
            leg = False
        elif support != _BOTH:
            leg = True
        elif math.isfinite(d):
            leg = abs(d) > modes.h0_prime_m and not loop_moved_too_far[loop]
        loop_support[loop], loop_leg[loop] = support, leg

    # Built from typed columns (a DataFrame of rows, then astype, costs some 3 ms).
    walk_commands = pd.DataFrame({
        name: np.array([command[k] for command in commands],
                       dtype=np.int64 if name in ("frame", "n_steps") else np.float64)
        for k, name in enumerate(WALK_COMMAND_COLUMNS)})
    steps = (pd.concat(step_tables, ignore_index=True)[list(STEP_COLUMNS)] if step_tables
             else pd.DataFrame({c: np.zeros(0, dtype=np.int64 if c == "walk" else np.float64)
                                for c in STEP_COLUMNS}))

    walking = np.zeros(n, dtype=bool)
    for start_s, duration_s in zip(walk_commands["time_s"], walk_commands["duration_s"],
                                   strict=True):
        walking |= (session.time_s >= start_s) & (session.time_s < start_s + duration_s)

    return ModePlan(
        motion_loop=motion_loop,
        locomotion_loop_start=(motion_loop % loops_per_locomotion == 0)
        & (np.arange(n) % frames_per_loop == 0),
        foot_height_diff_m=diff_m,
        requested_support=np.asarray(SUPPORTS)[loop_support[motion_loop]],
        leg_imitation=loop_leg[motion_loop] & ~walking,
        walking=walking,
        walk_commands=walk_commands,
        steps=steps,
    )
