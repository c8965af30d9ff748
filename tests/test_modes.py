"""Mode switching, the filter strategy and locomotion mapping (modes.py).

Every session here is built by hand from a standing skeleton (a few segment lengths) placed in
Kinect camera space from the Kinect conventions alone: right-handed, +x to the sensor's left,
+y up, +z away from the sensor, so a demonstrator facing the sensor faces -z and has his own
left towards -x. Expected frames, displacements and step counts are worked out by hand below.
"""

from __future__ import annotations

import dataclasses
import math
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from imitate_eval.config import Config, GaitConfig, LoopConfig, ModeConfig, load_config
from imitate_eval.modes import (
    STEP_COLUMNS,
    WALK_COMMAND_COLUMNS,
    body_rotation,
    displacement,
    foot_height_diff,
    plan_gait,
    plan_modes,
)
from imitate_eval.session import make_session
from imitate_eval.skeleton import JOINT_INDEX, TrackingState

REPO = Path(__file__).resolve().parents[1]

# --------------------------------------------------------------------------- skeleton builder

#: Segment lengths of the hand-made demonstrator (metres).
SHANK_M, THIGH_M, ANKLE_HEIGHT_M = 0.42, 0.45, 0.08
HIP_HALF_WIDTH_M, SHOULDER_HALF_WIDTH_M = 0.09, 0.18
TORSO_M, NECK_M, HEAD_M = 0.45, 0.08, 0.12
UPPER_ARM_M, FOREARM_M, HAND_M = 0.28, 0.25, 0.08
FOOT_FORWARD_M, FOOT_POINT_HEIGHT_M = 0.12, 0.03
CAMERA_HEIGHT_M, DISTANCE_M = 0.8, 2.5

J = JOINT_INDEX


def standing_body() -> np.ndarray:
    """(25, 3) points in the demonstrator's body frame (forward, left, up), origin on the floor
    between the feet."""
    hip_m = ANKLE_HEIGHT_M + SHANK_M + THIGH_M
    shoulder_m = hip_m + TORSO_M
    body = np.zeros((25, 3))
    body[J["SpineBase"]] = (0, 0, hip_m)
    body[J["SpineMid"]] = (0, 0, hip_m + TORSO_M / 2)
    body[J["SpineShoulder"]] = (0, 0, shoulder_m)
    body[J["Neck"]] = (0, 0, shoulder_m + NECK_M)
    body[J["Head"]] = (0, 0, shoulder_m + NECK_M + HEAD_M)
    for side, sign in (("Left", 1.0), ("Right", -1.0)):
        s_y, h_y = sign * SHOULDER_HALF_WIDTH_M, sign * HIP_HALF_WIDTH_M
        body[J[f"Shoulder{side}"]] = (0, s_y, shoulder_m)
        body[J[f"Elbow{side}"]] = (0, s_y, shoulder_m - UPPER_ARM_M)
        body[J[f"Wrist{side}"]] = (0, s_y, shoulder_m - UPPER_ARM_M - FOREARM_M)
        body[J[f"Hand{side}"]] = (0, s_y, shoulder_m - UPPER_ARM_M - FOREARM_M - HAND_M / 2)
        body[J[f"HandTip{side}"]] = (0, s_y, shoulder_m - UPPER_ARM_M - FOREARM_M - HAND_M)
        body[J[f"Thumb{side}"]] = (0.03, s_y, shoulder_m - UPPER_ARM_M - FOREARM_M - HAND_M / 2)
        body[J[f"Hip{side}"]] = (0, h_y, hip_m)
        body[J[f"Knee{side}"]] = (0, h_y, ANKLE_HEIGHT_M + SHANK_M)
        body[J[f"Ankle{side}"]] = (0, h_y, ANKLE_HEIGHT_M)
        body[J[f"Foot{side}"]] = (FOOT_FORWARD_M, h_y, FOOT_POINT_HEIGHT_M)
    return body


def yaw_about_up(angle_rad: float) -> np.ndarray:
    """Rotation about the vertical (counter-clockwise seen from above) in (forward, left, up)."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def body_to_camera(body_points: np.ndarray, *, camera_yaw_rad: float = 0.0,
                   offset_m: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    """Place body-frame points (forward, left, up) in Kinect camera space.

    At camera_yaw_rad = 0 the demonstrator stands DISTANCE_M in front of the sensor facing it:
    forward = -z, left = -x, up = +y. A non-zero camera_yaw_rad and offset move the whole scene
    (the demonstrator relative to the camera); the planner's answers must not change.
    """
    forward, left, up = np.array([0, 0, -1.0]), np.array([-1.0, 0, 0]), np.array([0, 1.0, 0])
    rotation = np.column_stack([forward, left, up])  # body axes -> camera axes
    c, s = math.cos(camera_yaw_rad), math.sin(camera_yaw_rad)
    scene_yaw = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])  # about camera +y
    origin = np.array([offset_m[0], -CAMERA_HEIGHT_M, DISTANCE_M + offset_m[1]])
    return (body_points @ rotation.T + origin) @ scene_yaw.T


def lift_foot(body: np.ndarray, side: str, height_m: float) -> np.ndarray:
    """A copy with one foot (ankle, foot point, half as much the knee) raised."""
    out = body.copy()
    out[J[f"Ankle{side}"], 2] += height_m
    out[J[f"Foot{side}"], 2] += height_m
    out[J[f"Knee{side}"], 2] += height_m / 2
    return out


def move_foot(body: np.ndarray, side: str, forward_m: float, left_m: float) -> np.ndarray:
    """A copy with one foot (ankle, foot point, knee) slid on the floor."""
    out = body.copy()
    for joint in ("Ankle", "Foot", "Knee"):
        out[J[f"{joint}{side}"], :2] += (forward_m, left_m)
    return out


def pose(body: np.ndarray, forward_m: float = 0.0, left_m: float = 0.0,
         yaw_rad: float = 0.0) -> np.ndarray:
    """The whole body turned about its vertical axis through SpineBase, then moved."""
    return body @ yaw_about_up(yaw_rad).T + np.array([forward_m, left_m, 0.0])


def session_of(body_frames: list[np.ndarray] | np.ndarray, **placement):
    frames = np.stack([body_to_camera(b, **placement) for b in body_frames])
    return make_session(frames)


def config(*, frames_per_loop: int = 1, loops_per_locomotion: int = 10,
           step_duration_s: float = 0.4, **modes) -> Config:
    """An explicit configuration, so that the expectations do not follow the defaults."""
    mode_values = dict(h0_m=0.05, h0_prime_m=0.02, consecutive_loops=3, d0_m=0.15,
                       d0_prime_m=0.03, omega0_rad=0.3)
    mode_values.update(modes)
    return Config(loops=LoopConfig(motion_loop_frames=frames_per_loop,
                                   locomotion_loop_motion_loops=loops_per_locomotion),
                  modes=ModeConfig(**mode_values),
                  gait=GaitConfig(max_step_x_m=0.04, max_step_y_m=0.04, max_step_yaw_rad=0.35,
                                  step_duration_s=step_duration_s))


STAND = standing_body()


def lift_session(n: int, lifted: range, side: str = "Left", height_m: float = 0.07,
                 **placement):
    return session_of([lift_foot(STAND, side, height_m) if f in lifted else STAND
                       for f in range(n)], **placement)


def support_changes(requested: np.ndarray) -> list[tuple[int, str]]:
    """(frame, new support) wherever the request changes."""
    changes = np.flatnonzero(requested[1:] != requested[:-1]) + 1
    return [(int(f), str(requested[f])) for f in changes]


# --------------------------------------------------------------------------- foot heights


def test_foot_height_difference_is_left_minus_right_and_ignores_tiptoe():
    lifted = body_to_camera(lift_foot(STAND, "Left", 0.07))
    assert foot_height_diff(lifted) == pytest.approx(0.07)
    lifted_right = body_to_camera(lift_foot(STAND, "Right", 0.04))
    assert foot_height_diff(lifted_right) == pytest.approx(-0.04)
    # Heel up, toes on the floor: the lower point of the foot has not left the ground.
    tiptoe = STAND.copy()
    tiptoe[J["AnkleLeft"], 2] += 0.06
    assert foot_height_diff(body_to_camera(tiptoe)) == pytest.approx(0.0, abs=1e-12)


def test_lowest_point_rule_falls_back_to_the_ankles_like_for_like():
    points = body_to_camera(lift_foot(STAND, "Right", 0.08))
    points[J["FootLeft"]] = np.nan
    # Both ankles: 0.08 m difference; mixing foot and ankle would give 0.08 + 0.05.
    assert foot_height_diff(points, "lowest") == pytest.approx(-0.08)
    points[J["AnkleLeft"]] = np.nan
    assert np.isnan(foot_height_diff(points, "lowest"))


def test_ankle_and_foot_must_agree_and_the_smaller_difference_counts():
    # Right ankle 0.08 higher, right foot point 0.06 higher: the foot is 0.06 up.
    body = lift_foot(STAND, "Right", 0.06)
    body[J["AnkleRight"], 2] += 0.02
    assert foot_height_diff(body_to_camera(body)) == pytest.approx(-0.06)
    # One point jittering 5 cm up (the other foot down) lifts nothing; the lowest-point rule
    # takes the jitter for a lift.
    jitter = STAND.copy()
    jitter[J["FootRight"], 2] += 0.05
    assert foot_height_diff(body_to_camera(jitter)) == 0.0
    assert foot_height_diff(body_to_camera(jitter), "lowest") == pytest.approx(-0.05 + 0.0)
    # Ankle up on one side, foot point up on the other: they disagree, no evidence of a lift.
    crossed = STAND.copy()
    crossed[J["AnkleLeft"], 2] += 0.06
    crossed[J["FootRight"], 2] += 0.06
    assert foot_height_diff(body_to_camera(crossed)) == 0.0
    # A missing point: no evidence.
    points = body_to_camera(lift_foot(STAND, "Right", 0.08))
    points[J["FootLeft"]] = np.nan
    assert np.isnan(foot_height_diff(points))


def test_a_jittering_foot_point_never_asks_for_single_support():
    # FootRight jumps by 4-6 cm now and then, for up to four frames (seen on tracked joints of
    # real takes); the ankles stay down. No lift; the lowest-point rule switches.
    offsets = [0.0, 0.045, 0.0, 0.055, 0.06, 0.055, 0.058, 0.0, 0.04, 0.0] * 6
    frames = []
    for offset in offsets:
        body = STAND.copy()
        body[J["FootRight"], 2] += offset
        frames.append(body)
    session = session_of(frames)
    # h0 = 4 cm: this skeleton's foot point sits 5 cm below its ankle, which caps what a
    # jittering foot point can fake under the lowest-point rule.
    assert (plan_modes(session, config(h0_m=0.04)).requested_support == "both").all()
    lowest = plan_modes(session, config(h0_m=0.04, lift_points="lowest"))
    assert (lowest.requested_support != "both").any()


def test_release_below_h0_release_is_hysteresis():
    # The lifted foot comes down to 4 cm (below h0 = 5 cm, above the release height 3 cm) for
    # 10 frames: the robot stays on one foot; at 2 cm it lands after three loops.
    heights = [0.0] * 5 + [0.07] * 10 + [0.04] * 10 + [0.02] * 10
    session = session_of([lift_foot(STAND, "Left", h) for h in heights])
    plan = plan_modes(session, config(h0_release_m=0.03))
    assert support_changes(plan.requested_support) == [(7, "right"), (27, "both")]
    paper = plan_modes(session, config(h0_release_m=0.05))   # the paper: release at h0
    assert support_changes(paper.requested_support) == [(7, "right"), (17, "both")]


# --------------------------------------------------------------------------- support switching


@pytest.mark.parametrize("side, expected", [("Left", "right"), ("Right", "left")])
def test_lift_switches_after_three_loops_and_back(side, expected):
    # Lifted from frame 10 to 39. One frame per loop: detections at 10, 11, 12 -> single from 12;
    # down from 40: 40, 41, 42 -> double from 42. Lifting the LEFT foot = standing on the right.
    plan = plan_modes(lift_session(60, range(10, 40), side), config())
    assert support_changes(plan.requested_support) == [(12, expected), (42, "both")]


def test_lift_with_longer_motion_loops_switches_on_loop_boundaries():
    # Four frames per loop: loops start at 0, 4, 8, 12, ...; their first frames see the lift
    # (frames 10..45) at 12, 16, 20 -> single from frame 20; down at 48, 52, 56 -> both from 56.
    session = lift_session(70, range(10, 46))
    plan = plan_modes(session, config(frames_per_loop=4))
    assert support_changes(plan.requested_support) == [(20, "right"), (56, "both")]
    assert np.array_equal(plan.motion_loop, np.arange(70) // 4)


@pytest.mark.parametrize("length", [1, 2])
def test_leaping_error_of_one_or_two_frames_never_switches(length):
    # A Kinect leap: the left foot jumps 10 cm for one or two frames, during double support...
    plan = plan_modes(lift_session(40, range(10, 10 + length), height_m=0.10), config())
    assert (plan.requested_support == "both").all()
    # ...and the standing foot leaps back down for as long during single support.
    frames = [lift_foot(STAND, "Left", 0.07) if 5 <= f < 35 and f not in (20, 21)[:length]
              else STAND for f in range(45)]
    plan = plan_modes(session_of(frames), config())
    assert support_changes(plan.requested_support) == [(7, "right"), (37, "both")]


def test_consecutive_run_must_be_the_same_foot():
    # Left up, right up, left up: three loops above h0 but never three of the same foot.
    frames = [STAND] * 10 + [lift_foot(STAND, s, 0.08) for s in ("Left", "Right", "Left")] \
        + [STAND] * 10
    plan = plan_modes(session_of(frames), config())
    assert (plan.requested_support == "both").all()


def test_missing_points_hold_without_changing_anything():
    # The lift starts at frame 10, frame 11 has no left ankle: loops 10, 12, 13 count -> 13.
    session = lift_session(30, range(10, 30))
    points = session.points_m.copy()
    points[11, [J["AnkleLeft"], J["FootLeft"]]] = np.nan
    plan = plan_modes(make_session(points), config())
    assert support_changes(plan.requested_support) == [(13, "right")]
    assert len(plan.requested_support) == 30

    # A still demonstrator with random holes (even whole frames): no switch, no walk, no frame
    # lost, and a missing foot or hip never raises.
    rng = np.random.default_rng(3)
    points = session_of([STAND] * 120).points_m.copy()
    holes = rng.random(points.shape[:2]) < 0.3
    points[holes] = np.nan
    points[50:53] = np.nan
    plan = plan_modes(make_session(points), config())
    assert (plan.requested_support == "both").all()
    assert not plan.walking.any() and plan.walk_commands.empty
    assert all(len(a) == 120 for a in (plan.motion_loop, plan.foot_height_diff_m,
                                      plan.leg_imitation, plan.locomotion_loop_start))


def test_not_tracked_state_is_no_evidence_even_with_coordinates():
    session = lift_session(30, range(10, 30))
    state = np.full((30, 25), TrackingState.TRACKED, dtype=np.int8)
    state[11, J["AnkleLeft"]] = TrackingState.NOT_TRACKED
    state[11, J["FootLeft"]] = TrackingState.NOT_TRACKED
    plan = plan_modes(make_session(session.points_m, joint_state=state), config())
    assert support_changes(plan.requested_support) == [(13, "right")]


def test_inferred_points_give_no_evidence_unless_allowed():
    # The lift starts at frame 10, its first two frames seen on inferred points only. Taking
    # inferred points as evidence switches after loops 10, 11, 12; the default (tracked points
    # only) and the mapping's "hold" policy wait for 12, 13, 14.
    session = lift_session(30, range(10, 30))
    state = np.full((30, 25), TrackingState.TRACKED, dtype=np.int8)
    state[10:12, [J["AnkleLeft"], J["FootLeft"]]] = TrackingState.INFERRED
    observed = make_session(session.points_m, joint_state=state)
    inferred_too = config(evidence="tracked_or_inferred")
    hold = dataclasses.replace(inferred_too, mapping=dataclasses.replace(
        Config().mapping, inferred_policy="hold"))
    assert support_changes(plan_modes(observed, inferred_too).requested_support) == [
        (12, "right")]
    assert support_changes(plan_modes(observed, config()).requested_support) == [(14, "right")]
    assert support_changes(plan_modes(observed, hold).requested_support) == [(14, "right")]


# --------------------------------------------------------------------------- leg filters


def test_h0_prime_filter_allows_leg_imitation_only_above_it_in_double_support():
    heights = [0.0, 0.01, 0.03, 0.04, 0.015, 0.0, -0.03, -0.01, 0.0]
    frames = [lift_foot(STAND, "Left", h) if h >= 0 else lift_foot(STAND, "Right", -h)
              for h in heights]
    plan = plan_modes(session_of(frames), config())
    assert (plan.requested_support == "both").all()  # below h0 = 5 cm throughout
    expected = [abs(h) > 0.02 for h in heights]
    assert plan.leg_imitation.tolist() == expected
    assert plan.foot_height_diff_m == pytest.approx(heights)


def test_d0_prime_filter_stops_leg_imitation_in_the_loop_a_foot_slides():
    # Left foot 3 cm up (> h0'), sliding 5 cm forward at frame 8 and 2 cm more at frame 12:
    # the 5 cm loop (> d0' = 3 cm) loses leg imitation, the 2 cm one keeps it; the next loop
    # without such a displacement gets it back.
    raised = lift_foot(STAND, "Left", 0.03)
    frames = [raised] * 8 + [move_foot(raised, "Left", 0.05, 0)] * 4 \
        + [move_foot(raised, "Left", 0.07, 0)] * 4
    plan = plan_modes(session_of(frames), config())
    expected = np.ones(16, dtype=bool)
    expected[8] = False
    assert plan.leg_imitation.tolist() == expected.tolist()
    # The same with the RIGHT (lower) foot sliding: either foot counts.
    frames = [raised] * 8 + [move_foot(raised, "Right", 0, -0.04)] * 8
    assert plan_modes(session_of(frames), config()).leg_imitation.tolist() == \
        expected[:16].tolist()


def test_single_support_imitates_the_lifted_leg_even_when_it_moves():
    frames = [STAND] * 3 + [move_foot(lift_foot(STAND, "Left", 0.15), "Left", 0.1 * (f % 2), 0)
                            for f in range(12)]
    plan = plan_modes(session_of(frames), config())
    single = plan.requested_support == "right"
    assert single[5:].all() and not single[:5].any()
    # Frames 3, 4: still double support, above h0'; at 3 the foot has not moved horizontally
    # (imitated), at 4 it swung 10 cm (> d0', not imitated). From 5, single support: imitated
    # although it keeps swinging 10 cm per loop.
    assert plan.leg_imitation.tolist() == [False] * 3 + [True, False] + [True] * 10


def test_leg_filter_holds_through_a_frame_without_feet():
    frames = [lift_foot(STAND, "Left", 0.03)] * 6
    session = session_of(frames)
    points = session.points_m.copy()
    points[3, [J["AnkleLeft"], J["AnkleRight"], J["FootLeft"], J["FootRight"]]] = np.nan
    plan = plan_modes(make_session(points), config())
    assert plan.leg_imitation.all()
    assert np.isnan(plan.foot_height_diff_m[3])


# --------------------------------------------------------------------------- locomotion maths


def paper_omega(hips_prev: np.ndarray, hips_cur: np.ndarray) -> float:
    """Eqs. (24)-(27) transcribed literally (arccos and the case split)."""
    vp = (hips_prev[1] - hips_prev[0]) * (1, 0, 1)
    vc = (hips_cur[1] - hips_cur[0]) * (1, 0, 1)
    up = np.array([0.0, 1.0, 0.0])
    cos = lambda a, b: np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1)  # noqa: E731
    magnitude = math.acos(cos(vc, vp))
    n_plt = np.cross(up, vp)
    theta = math.acos(cos(vc, n_plt))
    return magnitude if theta <= math.pi / 2 else -magnitude


def paper_displacement(prev: np.ndarray, cur: np.ndarray) -> tuple[float, float]:
    """Eqs. (28)-(33) transcribed literally; returns (dx, dy) as printed."""
    base = J["SpineBase"]
    v = (cur[base] - prev[base]) * (1, 0, 1)
    length = math.hypot(cur[base, 0] - prev[base, 0], cur[base, 2] - prev[base, 2])
    vp = (prev[J["HipRight"]] - prev[J["HipLeft"]]) * (1, 0, 1)
    n_plt = np.cross([0.0, 1.0, 0.0], vp)
    cos = lambda a, b: np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1)  # noqa: E731
    theta = math.acos(cos(v, n_plt))
    magnitude = math.pi - math.acos(cos(v, vp))
    phi = magnitude if theta <= math.pi / 2 else -magnitude
    return length * math.sin(phi), length * math.cos(phi)


@pytest.mark.parametrize("camera_yaw", [0.0, 0.7, -2.4, 3.0])
def test_side_step_turn_and_combination_in_robot_convention(camera_yaw):
    placement = dict(camera_yaw_rad=camera_yaw, offset_m=(0.4, -0.3))
    before = body_to_camera(STAND, **placement)
    cases = [  # (forward, left, yaw) of the demonstrator in his own frame before the move
        (0.0, 0.30, 0.0),     # a step to HIS left: dy > 0
        (0.0, -0.25, 0.0),    # to his right
        (0.20, 0.0, 0.0),     # forward
        (-0.12, 0.08, 0.0),   # back and left
        (0.0, 0.0, 0.5),      # a counter-clockwise turn seen from above: dyaw > 0
        (0.0, 0.0, -1.2),
        (0.15, -0.10, 0.8),   # moved and turned
    ]
    for forward, left, yaw in cases:
        after = body_to_camera(pose(STAND, forward, left, yaw), **placement)
        dx, dy = displacement(before, after)
        omega = body_rotation(before[[J["HipLeft"], J["HipRight"]]],
                              after[[J["HipLeft"], J["HipRight"]]])
        assert (dx, dy, omega) == pytest.approx((forward, left, yaw), abs=1e-12)
        # The printed equations give the same numbers (their y is already to the left), to the
        # precision arccos keeps near 0 and pi (~1e-8 rad); they are undefined for no
        # displacement at all.
        if (forward, left) != (0.0, 0.0):
            assert paper_displacement(before, after) == pytest.approx((forward, left), abs=1e-7)
        assert paper_omega(before[[J["HipLeft"], J["HipRight"]]],
                           after[[J["HipLeft"], J["HipRight"]]]) == pytest.approx(yaw, abs=1e-7)


def test_locomotion_maths_is_vectorised_and_nan_safe():
    rng = np.random.default_rng(7)
    prev = rng.normal(size=(50, 25, 3))
    cur = rng.normal(size=(50, 25, 3))
    dx, dy = displacement(prev, cur)
    omega = body_rotation(prev[:, [J["HipLeft"], J["HipRight"]]],
                          cur[:, [J["HipLeft"], J["HipRight"]]])
    assert dx.shape == dy.shape == omega.shape == (50,)
    for i in range(50):
        assert (dx[i], dy[i]) == pytest.approx(paper_displacement(prev[i], cur[i]), abs=1e-7)
        assert omega[i] == pytest.approx(
            paper_omega(prev[i, [J["HipLeft"], J["HipRight"]]],
                        cur[i, [J["HipLeft"], J["HipRight"]]]), abs=1e-6)
    prev[0, J["HipLeft"]] = np.nan
    cur[1, J["SpineBase"]] = np.nan
    dx, dy = displacement(prev[:2], cur[:2])
    omega = body_rotation(prev[:2, [J["HipLeft"], J["HipRight"]]],
                          cur[:2, [J["HipLeft"], J["HipRight"]]])
    assert np.isnan(dx).all() and np.isnan(dy).all() and np.isnan(omega[0])


# --------------------------------------------------------------------------- gait


def compose_steps(steps: pd.DataFrame) -> tuple[float, float, float]:
    """Final base pose from steps each given in the frame at the step's start (SE(2))."""
    x = y = yaw = 0.0
    for dx, dy, dyaw in steps[["dx_m", "dy_m", "dyaw_rad"]].to_numpy():
        x += dx * math.cos(yaw) - dy * math.sin(yaw)
        y += dx * math.sin(yaw) + dy * math.cos(yaw)
        yaw += dyaw
    return x, y, yaw


GAIT = GaitConfig(max_step_x_m=0.04, max_step_y_m=0.05, max_step_yaw_rad=0.35,
                  step_duration_s=0.5)


@pytest.mark.parametrize("command, n_steps", [
    ((0.30, 0.0, 0.0), 8),       # 0.30 / 0.04 = 7.5 -> 8
    ((0.0, -0.30, 0.0), 6),      # 0.30 / 0.05 = 6 exactly
    ((0.12, 0.15, 0.0), 5),      # ellipse: hypot(3, 3) = 4.24 -> 5
    ((0.0, 0.0, 1.0), 3),        # 1.0 / 0.35 = 2.86 -> 3
    ((-0.08, 0.05, -0.7), 5),    # hypot(2, 1) = 2.24 -> 3 straight, 0.7 / 0.35 = 2 turning
    ((0.0, 0.0, 0.0), 0),
])
def test_plan_gait_splits_within_limits_and_adds_up(command, n_steps):
    steps = plan_gait(*command, GAIT)
    assert list(steps.columns) == ["start_time_s", "end_time_s", "dx_m", "dy_m", "dyaw_rad"]
    assert len(steps) == n_steps
    assert ((steps["dx_m"] / GAIT.max_step_x_m) ** 2
            + (steps["dy_m"] / GAIT.max_step_y_m) ** 2 <= 1 + 1e-9).all()
    assert (steps["dyaw_rad"].abs() <= GAIT.max_step_yaw_rad + 1e-12).all()
    assert compose_steps(steps) == pytest.approx(command, abs=1e-12)
    assert steps["start_time_s"].tolist() == pytest.approx([0.5 * i for i in range(n_steps)])
    assert (steps["end_time_s"] - steps["start_time_s"]).tolist() == \
        pytest.approx([0.5] * n_steps)


def test_plan_gait_rejects_a_non_finite_command():
    with pytest.raises(ValueError, match="finite"):
        plan_gait(math.nan, 0.0, 0.0, GAIT)


# --------------------------------------------------------------------------- walking


def walk_session(after_body: np.ndarray, n: int = 40, move_frame: int = 13, **placement):
    return session_of([STAND if f < move_frame else after_body for f in range(n)], **placement)


@pytest.mark.parametrize("camera_yaw, offset", [(0.0, (0.0, 0.0)), (1.1, (0.5, 0.7)),
                                                (-2.8, (-1.0, 0.2))])
def test_side_step_starts_one_walk_at_the_next_locomotion_loop(camera_yaw, offset):
    # Locomotion loops start at frames 0, 10, 20, 30; the move happens at frame 13, so the
    # start at 20 compares with 10 and asks for 0.30 m to the left: 8 steps of 0.04 m...
    session = walk_session(pose(STAND, 0, 0.30), camera_yaw_rad=camera_yaw, offset_m=offset)
    plan = plan_modes(session, config())
    commands = plan.walk_commands
    assert list(commands.columns) == list(WALK_COMMAND_COLUMNS)
    assert len(commands) == 1
    walk = commands.iloc[0]
    assert walk["frame"] == 20 and walk["time_s"] == pytest.approx(20 / 30)
    assert (walk["dx_m"], walk["dy_m"], walk["dyaw_rad"]) == pytest.approx((0, 0.30, 0),
                                                                           abs=1e-12)
    assert walk["n_steps"] == 8 and walk["duration_s"] == pytest.approx(3.2)
    # ...walking from frame 20 for 3.2 s, i.e. to the end of this 40-frame session.
    assert plan.walking.tolist() == [False] * 20 + [True] * 20
    assert not plan.leg_imitation[20:].any()
    assert (plan.requested_support == "both").all()
    steps = plan.steps
    assert list(steps.columns) == list(STEP_COLUMNS)
    assert (steps["walk"] == 0).all() and len(steps) == 8
    assert steps["start_time_s"].iloc[0] == pytest.approx(20 / 30)
    assert compose_steps(steps) == pytest.approx((0, 0.30, 0), abs=1e-12)


def test_walking_lasts_the_plan_then_double_support_resumes():
    # 0.10 m forward = 3 steps (0.10 / 0.04 = 2.5) of 0.41 s = 1.23 s from t = 20/30 s, so up to
    # t = 1.8967 s: frames 20..56 (56/30 = 1.867 s, 57/30 = 1.9 s).
    session = walk_session(pose(STAND, 0.10, 0), n=80)
    plan = plan_modes(session, config(d0_m=0.08, step_duration_s=0.41))
    assert plan.walk_commands["n_steps"].tolist() == [3]
    assert plan.walk_commands["duration_s"].iloc[0] == pytest.approx(1.23)
    assert plan.walking.tolist() == [False] * 20 + [True] * 37 + [False] * 23
    assert plan.walk_commands["dx_m"].iloc[0] == pytest.approx(0.10)
    assert (plan.requested_support == "both").all()
    # After the walk, the filters are back: no height difference, no leg imitation; and the
    # start at 60 compares with the walk's own start (20): nothing moved since, no new walk.
    assert not plan.leg_imitation.any() and len(plan.walk_commands) == 1


def test_turn_in_place_walks_with_the_turn_only():
    session = walk_session(pose(STAND, yaw_rad=0.5))
    plan = plan_modes(session, config())
    walk = plan.walk_commands.iloc[0]
    # The feet move 0.09 * 0.5 rad < d0: a turn, no translation; 0.5 / 0.35 -> 2 steps.
    assert (walk["dx_m"], walk["dy_m"], walk["dyaw_rad"]) == pytest.approx((0, 0, 0.5),
                                                                           abs=1e-12)
    assert walk["n_steps"] == 2


def turned(hips_yaw_rad: float, legs_yaw_rad: float) -> np.ndarray:
    """The demonstrator with his hips and upper body turned by one angle and his legs (knees,
    ankles, feet) by another, both about the vertical through SpineBase."""
    out = pose(STAND, yaw_rad=hips_yaw_rad)
    legs = pose(STAND, yaw_rad=legs_yaw_rad)
    for side in ("Left", "Right"):
        for joint in ("Knee", "Ankle", "Foot"):
            out[J[f"{joint}{side}"]] = legs[J[f"{joint}{side}"]]
    return out


def test_a_hip_twist_on_planted_feet_is_not_a_turn():
    # 31 degrees of hips (more than omega0 = 0.3 rad), the feet where they were: no walk.
    twist = turned(math.radians(31), 0.0)
    plan = plan_modes(walk_session(twist), config())
    assert plan.walk_commands.empty and not plan.walking.any()
    # The paper's hip-only rule turns the robot by the hips' angle.
    paper = plan_modes(walk_session(twist), config(turn_rule="hips"))
    assert paper.walk_commands["dyaw_rad"].tolist() == pytest.approx([math.radians(31)])
    # Hips 0.5 rad: feet turning the same way by less than half of omega0 (0.15 rad) leave it a
    # twist; by more, it is a turn of the hips' 0.5 rad; the other way round, no turn.
    for legs_yaw, expected in ((0.12, None), (0.2, 0.5), (-0.2, None)):
        plan = plan_modes(walk_session(turned(0.5, legs_yaw)), config())
        turns = plan.walk_commands["dyaw_rad"].tolist()
        assert turns == ([] if expected is None else pytest.approx([expected])), legs_yaw


def test_one_foot_reaching_out_does_not_walk_but_both_feet_do():
    reach = move_foot(STAND, "Left", 0.0, 0.30)
    plan = plan_modes(walk_session(reach), config())
    assert plan.walk_commands.empty and not plan.walking.any()
    # A lunge: the left foot 0.40 m out, the body 0.20 m after it (more than d0), the right
    # foot where it was: still one foot only.
    lunge = move_foot(move_foot(pose(STAND, 0, 0.20), "Left", 0, 0.20), "Right", 0, -0.20)
    plan = plan_modes(walk_session(lunge), config())
    assert plan.walk_commands.empty and not plan.walking.any()
    # Both feet (the whole body) moving the same 0.30 m does.
    plan = plan_modes(walk_session(pose(STAND, 0, 0.30)), config())
    assert len(plan.walk_commands) == 1


def test_nothing_switches_or_starts_while_walking():
    # Walk 1 at frame 20 (0.30 m left, 8 steps of 0.41 s = 3.28 s: frames 20..118, since
    # 118/30 = 3.933 s < 20/30 + 3.28 = 3.947 s < 119/30). Meanwhile the demonstrator steps
    # another 0.30 m (frame 25) and lifts a foot 10 cm (frames 40..59): neither counts while the
    # robot walks. The first start after the walk (120) compares with the walk's start (20) and
    # catches up the second step.
    frames = []
    for f in range(140):
        body = pose(STAND, 0, 0.0 if f < 13 else 0.30 if f < 25 else 0.60)
        frames.append(lift_foot(body, "Left", 0.10) if 40 <= f < 60 else body)
    plan = plan_modes(session_of(frames), config(step_duration_s=0.41))
    assert plan.walk_commands["frame"].tolist() == [20, 120]
    assert plan.walk_commands["dy_m"].tolist() == pytest.approx([0.30, 0.30])
    assert np.flatnonzero(plan.walking[:120]).tolist() == list(range(20, 119))
    assert (plan.requested_support == "both").all()


def test_the_steps_table_is_plan_gait_of_each_walk_at_its_start():
    # Two walks (as above): plan.steps is plan_gait's table of each walk command, its times
    # moved to the walk's start, one after the other, with the walk's row number; the same
    # values and dtypes as building it from those tables with pandas.
    frames = [pose(STAND, 0, 0.0 if f < 13 else 0.30 if f < 25 else 0.60) for f in range(140)]
    gait_config = config(step_duration_s=0.41)
    plan = plan_modes(session_of(frames), gait_config)
    tables = []
    for k, command in enumerate(plan.walk_commands.itertuples()):
        steps = plan_gait(command.dx_m, command.dy_m, command.dyaw_rad, gait_config.gait)
        assert len(steps) == command.n_steps
        tables.append(steps.assign(walk=k, start_time_s=steps["start_time_s"] + command.time_s,
                                   end_time_s=steps["end_time_s"] + command.time_s))
    expected = pd.concat(tables, ignore_index=True)[list(STEP_COLUMNS)]
    assert len(tables) == 2
    pd.testing.assert_frame_equal(plan.steps, expected, check_exact=True)


@pytest.mark.parametrize("n", [0, 1, 5])
def test_typed_table_is_pandas_own_table(n):
    from imitate_eval.modes import typed_table

    rng = np.random.default_rng(n)
    columns = {"frame": np.arange(n, dtype=np.int64), "time_s": rng.normal(size=n),
               "flag": rng.normal(size=n) > 0, "n_steps": np.arange(n, dtype=np.int64) * 3,
               "dx_m": rng.normal(size=n)}
    table = typed_table(columns)
    pd.testing.assert_frame_equal(table, pd.DataFrame(columns), check_exact=True)
    assert table.columns.dtype == pd.DataFrame(columns).columns.dtype
    # Its own copy of the data and of the column names: changing one table changes no other.
    table.iloc[:, 1] = 7.0
    table.columns.name = "renamed"
    assert typed_table(columns).columns.name is None
    assert (columns["time_s"] != 7.0).all() or n == 0


def test_single_support_on_one_foot_to_the_other_goes_through_double():
    # Left foot up (frames 5..19), then the right foot up instead (20..39): the lifted foot is
    # now below the other, so three loops later (22) both feet, three more (25) the left foot.
    frames = [STAND] * 5 + [lift_foot(STAND, "Left", 0.1)] * 15 \
        + [lift_foot(STAND, "Right", 0.1)] * 20
    plan = plan_modes(session_of(frames), config())
    assert support_changes(plan.requested_support) == [(7, "right"), (22, "both"), (25, "left")]


def test_no_walk_starts_from_single_support():
    # Standing on the right foot (left lifted from frame 3, single from frame 5), the
    # demonstrator hops 0.3 m to his left: no walk while single...
    hopping = lift_foot(pose(STAND, 0, 0.30), "Left", 0.15)
    frames = [STAND] * 3 + [lift_foot(STAND, "Left", 0.15)] * 10 + [hopping] * 12 \
        + [pose(STAND, 0, 0.30)] * 15
    plan = plan_modes(session_of(frames), config())
    assert support_changes(plan.requested_support) == [(5, "right"), (27, "both")]
    # ...and back on both feet the next locomotion-loop start (30) compares with the last one
    # evaluated in double support (0) and catches up.
    assert plan.walk_commands["frame"].tolist() == [30]
    assert plan.walk_commands["dy_m"].iloc[0] == pytest.approx(0.30)


def test_thresholds_come_from_the_configuration():
    lift = lift_session(40, range(10, 40))
    assert support_changes(plan_modes(lift, config()).requested_support) == [(12, "right")]
    assert (plan_modes(lift, config(h0_m=0.10)).requested_support == "both").all()
    assert support_changes(plan_modes(lift, config(consecutive_loops=5)).requested_support) \
        == [(14, "right")]
    step = walk_session(pose(STAND, 0, 0.30))
    assert plan_modes(step, config(d0_m=0.5)).walk_commands.empty
    turn = walk_session(pose(STAND, yaw_rad=0.5))
    assert plan_modes(turn, config(omega0_rad=1.0)).walk_commands.empty
    # A 15-loop locomotion loop: starts at 0, 15, 30 -> the walk starts at frame 15.
    assert plan_modes(step, config(loops_per_locomotion=15)).walk_commands["frame"].tolist() \
        == [15]
    # A 2 cm h0' instead of 5 cm: a 3 cm lift is imitated, not under 4 cm.
    low = lift_session(10, range(10), height_m=0.03)
    assert plan_modes(low, config()).leg_imitation.all()
    assert not plan_modes(low, config(h0_prime_m=0.04)).leg_imitation.any()


def test_locomotion_loop_starts_and_empty_session():
    plan = plan_modes(session_of([STAND] * 50), config(frames_per_loop=3, loops_per_locomotion=4))
    assert np.flatnonzero(plan.locomotion_loop_start).tolist() == [0, 12, 24, 36, 48]
    empty = plan_modes(make_session(np.zeros((0, 25, 3))), Config())
    assert len(empty.requested_support) == 0 and empty.walk_commands.empty
    assert list(empty.steps.columns) == list(STEP_COLUMNS)


def test_default_configuration_plans_a_still_demonstrator_as_double_support():
    plan = plan_modes(session_of([STAND] * 90), Config())
    assert (plan.requested_support == "both").all() and not plan.walking.any()
    assert not plan.leg_imitation.any()  # 0 height difference is not above h0'


# --------------------------------------------------------------------------- documentation


def test_configuration_doc_lists_every_key_with_its_default(tmp_path):
    text = (REPO / "docs" / "configuration.md").read_text(encoding="utf-8")
    defaults = Config().to_dict()
    for section, values in defaults.items():
        assert f"[{section}]" in text, section
        for key, value in values.items():
            row = re.search(rf"^\| `{key}` \|[^\n]*$", text, flags=re.MULTILINE)
            assert row, f"[{section}] {key} missing from docs/configuration.md"
            shown = f'"{value}"' if isinstance(value, str) else repr(value)
            assert f"`{shown}`" in row.group(0), f"[{section}] {key}: default {shown} not shown"
    # The documented example file loads, and sets what it says.
    example = re.search(r"```toml\n(.*?)```", text, flags=re.DOTALL).group(1)
    path = tmp_path / "example.toml"
    path.write_text(example, encoding="utf-8")
    loaded = load_config(path)
    assert loaded.modes.h0_m == 0.08 and loaded.loops.motion_loop_frames == 8
