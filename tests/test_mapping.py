"""GA-LVVJ mapping: sign conventions by hand, round trips, invariances, mirror, holds, head, hands.

Expected values come from NAO's documented conventions (facts sheet §4.3, §5: positive
ShoulderPitch lowers the arm, positive LShoulderRoll moves the left arm outward, LElbowRoll is
negative when bent, negative HipPitch swings the thigh forward, positive KneePitch bends the
knee), from hand-built skeletons, and from round trips through the forward model of synth.py.
"""

from __future__ import annotations

import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from imitate_eval.config import Config, MappingConfig
from imitate_eval.mapping import (
    CANONICAL_INDEX,
    CANONICAL_JOINTS,
    GALVVJ_JOINTS,
    JOINT_POINTS,
    PER_FRAME_RULES,
    AngleRules,
    FrameMapper,
    galvvj_angles,
    hand_openings,
    map_session,
    torso_frames,
)
from imitate_eval.session import make_session
from imitate_eval.skeleton import JOINT_INDEX, KINECT_JOINTS, MIRROR_JOINT, HandState, TrackingState
from imitate_eval.synth import BODY_SHAPES, BodyShape, pose_points

SHARED_DIR = Path(__file__).resolve().parents[2] / "shared"
REPO = Path(__file__).resolve().parents[1]

# A person facing the sensor: forward is -z, their left is -x, up is +y (Kinect camera space).
FORWARD, LEFT, UP = np.array([0.0, 0.0, -1.0]), np.array([-1.0, 0.0, 0.0]), np.array([0, 1.0, 0])

# NAO H25 V5 joint ranges, facts sheet §1.3 (radians); the round trips stay inside them.
NAO_LIMITS = {
    "ShoulderPitch": (-2.08567, 2.08567), "LShoulderRoll": (-0.314159, 1.32645),
    "RShoulderRoll": (-1.32645, 0.314159), "ElbowYaw": (-2.08567, 2.08567),
    "LElbowRoll": (-1.54462, -0.0349066), "RElbowRoll": (0.0349066, 1.54462),
    "LHipRoll": (-0.379435, 0.79046), "RHipRoll": (-0.79046, 0.379435),
    "HipPitch": (-1.53589, 0.48398), "KneePitch": (-0.0923279, 2.11255),
    "HeadYaw": (-2.08567, 2.08567), "HeadPitch": (-0.671952, 0.514872),
}


def nao_limits(joint: str) -> tuple[float, float]:
    return NAO_LIMITS.get(joint) or NAO_LIMITS[joint[1:]]


def identity_robot(lower: float = -np.inf, upper: float = np.inf) -> SimpleNamespace:
    """A robot that takes every canonical angle unchanged (for tests of the angle core)."""
    k = len(CANONICAL_JOINTS)
    return SimpleNamespace(joint_names=CANONICAL_JOINTS, lower_rad=np.full(k, lower),
                           upper_rad=np.full(k, upper),
                           canonical={name: (name, 1.0, 0.0) for name in CANONICAL_JOINTS})


#: Independent random poses, one per frame: the plain per-frame formulas, no continuity.
PER_FRAME = Config(mapping=MappingConfig(temporal_filter="none"))


def manual_skeleton(limbs: dict[str, np.ndarray] | None = None) -> np.ndarray:
    """One frame, built by hand: a rigid upright torso facing the sensor 2.5 m away.

    ``limbs`` gives link directions in the person's (forward, left, up) coordinates:
    ``upper_arm_L``, ``forearm_L``, ``thigh_L``, ``tibia_L`` (and ``_R``), ``head``. Defaults:
    arms and legs straight down, head up.
    """
    limbs = limbs or {}
    down = np.array([0.0, 0.0, -1.0])

    def camera(v: np.ndarray) -> np.ndarray:
        v = np.asarray(v, dtype=float)
        return v[0] * FORWARD + v[1] * LEFT + v[2] * UP

    base = np.array([0.1, -0.1, 2.5])
    p = {"SpineBase": base, "SpineMid": base + 0.25 * UP, "SpineShoulder": base + 0.5 * UP}
    p["Neck"] = p["SpineShoulder"] + 0.08 * UP
    p["Head"] = p["Neck"] + 0.14 * camera(limbs.get("head", (0, 0, 1)))
    for side, s in (("L", 1.0), ("R", -1.0)):
        name = "Left" if s > 0 else "Right"
        p[f"Shoulder{name}"] = p["SpineShoulder"] + 0.17 * s * LEFT - 0.04 * UP
        p[f"Elbow{name}"] = p[f"Shoulder{name}"] + 0.29 * camera(limbs.get(f"upper_arm_{side}",
                                                                          down))
        p[f"Wrist{name}"] = p[f"Elbow{name}"] + 0.25 * camera(limbs.get(f"forearm_{side}",
                                                                        (0.3, 0, -1)))
        p[f"Hip{name}"] = base + 0.08 * s * LEFT - 0.04 * UP
        p[f"Knee{name}"] = p[f"Hip{name}"] + 0.42 * camera(limbs.get(f"thigh_{side}", down))
        p[f"Ankle{name}"] = p[f"Knee{name}"] + 0.40 * camera(limbs.get(f"tibia_{side}", down))
    points = np.zeros((1, 25, 3))
    for name, value in p.items():
        points[0, JOINT_INDEX[name]] = value
    for name in KINECT_JOINTS:  # hands, feet, tips: a little beyond the limb ends
        if name not in p:
            points[0, JOINT_INDEX[name]] = base
    return points


def angles_of(points: np.ndarray, **kwargs) -> dict[str, float]:
    """One frame through the per-frame formulas (the conventions these tests check; the
    template, limb fit and leg plane are tested in test_mapping_noise.py)."""
    kwargs.setdefault("rules", PER_FRAME_RULES)
    result = galvvj_angles(points, **kwargs)
    return {name: float(result.angles_rad[0, i]) for i, name in enumerate(result.joint_names)}


def unit(*v: float) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v)


# ------------------------------------------------------------------------------ conventions


def test_canonical_joints_cover_the_robot_joints_once():
    assert len(set(CANONICAL_JOINTS)) == len(CANONICAL_JOINTS)
    assert "RHipYawPitch" not in CANONICAL_JOINTS  # mimics LHipYawPitch on NAO
    for name in GALVVJ_JOINTS:
        assert name in CANONICAL_INDEX


@pytest.mark.parametrize(("direction", "pitch"), [
    ((1, 0, 0), 0.0),                      # arm straight forward: the zero posture
    ((0, 0, -1), math.pi / 2),             # arm down: positive pitch lowers the arm (§5)
    ((0, 0, 1), -math.pi / 2),             # arm up
    ((1, 0, -1), math.pi / 4),             # half way down in front
])
def test_shoulder_pitch_follows_nao_sign(direction, pitch):
    a = angles_of(manual_skeleton({"upper_arm_L": unit(*direction),
                                   "upper_arm_R": unit(*direction)}))
    assert a["LShoulderPitch"] == pytest.approx(pitch, abs=1e-12)
    assert a["RShoulderPitch"] == pytest.approx(pitch, abs=1e-12)
    assert a["LShoulderRoll"] == pytest.approx(0.0, abs=1e-12)
    assert a["RShoulderRoll"] == pytest.approx(0.0, abs=1e-12)


def test_shoulder_roll_outward_is_positive_left_negative_right():
    a = angles_of(manual_skeleton({"upper_arm_L": unit(1, 1, 0), "upper_arm_R": unit(1, -1, 0)}))
    assert a["LShoulderRoll"] == pytest.approx(math.pi / 4, abs=1e-12)
    assert a["RShoulderRoll"] == pytest.approx(-math.pi / 4, abs=1e-12)
    assert a["LShoulderPitch"] == pytest.approx(0.0, abs=1e-12)


def test_elbow_roll_negative_left_positive_right_and_elbow_yaw():
    # Arms forward, forearms bent inward (towards the body's midline) by 90 deg: NAO's
    # ElbowRoll bends inward, LElbowRoll < 0 and RElbowRoll > 0, with ElbowYaw 0.
    a = angles_of(manual_skeleton({"upper_arm_L": (1, 0, 0), "forearm_L": (0, -1, 0),
                                   "upper_arm_R": (1, 0, 0), "forearm_R": (0, 1, 0)}))
    assert a["LElbowRoll"] == pytest.approx(-math.pi / 2, abs=1e-12)
    assert a["RElbowRoll"] == pytest.approx(math.pi / 2, abs=1e-12)
    assert a["LElbowYaw"] == pytest.approx(0.0, abs=1e-12)
    assert a["RElbowYaw"] == pytest.approx(0.0, abs=1e-12)
    # Forearms up: R_x(ey) R_z(er) e_x = (0, 0, 1) needs sin(er) sin(ey) = 1, so ey = -pi/2 on
    # the left (sin er = -1) and +pi/2 on the right.
    a = angles_of(manual_skeleton({"upper_arm_L": (1, 0, 0), "forearm_L": (0, 0, 1),
                                   "upper_arm_R": (1, 0, 0), "forearm_R": (0, 0, 1)}))
    assert a["LElbowYaw"] == pytest.approx(-math.pi / 2, abs=1e-12)
    assert a["RElbowYaw"] == pytest.approx(math.pi / 2, abs=1e-12)
    assert a["LElbowRoll"] == pytest.approx(-math.pi / 2, abs=1e-12)
    # A 60 deg bend keeps its magnitude (eq. 14: the angle between the links).
    a = angles_of(manual_skeleton({"upper_arm_L": (0, 0, -1), "forearm_L": unit(math.sqrt(3),
                                                                                  0, -1)}))
    assert a["LElbowRoll"] == pytest.approx(-math.pi / 3, abs=1e-12)


def test_hip_and_knee_follow_nao_signs():
    a = angles_of(manual_skeleton({
        "thigh_L": unit(1, 0, -1), "tibia_L": unit(1, 0, -1),      # thigh 45 deg forward
        "thigh_R": unit(0, -0.5, -math.sqrt(3) / 2), "tibia_R": (0, 0, -1)}))  # 30 deg out
    assert a["LHipPitch"] == pytest.approx(-math.pi / 4, abs=1e-12)
    assert a["LHipRoll"] == pytest.approx(0.0, abs=1e-12)
    assert a["LKneePitch"] == pytest.approx(0.0, abs=1e-12)
    assert a["RHipRoll"] == pytest.approx(-math.pi / 6, abs=1e-12)  # outward right is negative
    assert a["RHipPitch"] == pytest.approx(0.0, abs=1e-12)
    # The right tibia hangs straight down from a thigh rolled out by 30 deg: relative to the
    # thigh it is bent sideways, about an axis that is not the knee axis. A knee is a hinge,
    # so the bend's size is the 3-D angle between thigh and tibia (30 deg), a flexion; its
    # projection on the thigh's x-z plane (along the thigh) does not decide it.
    assert a["RKneePitch"] == pytest.approx(math.pi / 6, abs=1e-12)
    a = angles_of(manual_skeleton({"thigh_L": (0, 0, -1), "tibia_L": (-1, 0, 0)}))
    assert a["LKneePitch"] == pytest.approx(math.pi / 2, abs=1e-12)  # shank goes backward
    # Feet stay parallel to the torso base: ankle pitch cancels hip + knee, roll cancels roll.
    assert a["LAnklePitch"] == pytest.approx(-(a["LHipPitch"] + a["LKneePitch"]), abs=1e-12)
    assert a["LAnkleRoll"] == pytest.approx(-a["LHipRoll"], abs=1e-12)


def test_head_pitch_from_neck_head_vector_forward_is_positive():
    a = angles_of(manual_skeleton({"head": unit(math.sin(0.3), 0, math.cos(0.3))}))
    assert a["HeadPitch"] == pytest.approx(0.3, abs=1e-12)  # looking down
    assert a["HeadYaw"] == 0.0


def test_torso_frames_of_an_upright_person_facing_the_sensor():
    frames = torso_frames(manual_skeleton())
    expected = np.column_stack((FORWARD, LEFT, UP))
    for key in ("left_upper", "right_upper", "left_lower", "right_lower", "head"):
        np.testing.assert_allclose(frames[key][0], expected, atol=1e-12)


def test_dependency_table_names_kinect_points():
    for torso, table in JOINT_POINTS.items():
        assert set(table) == set(CANONICAL_JOINTS), torso
        for points in table.values():
            assert set(points) <= set(KINECT_JOINTS)
    assert "WristLeft" in JOINT_POINTS["segmented"]["LElbowYaw"]
    assert "WristLeft" not in JOINT_POINTS["segmented"]["LShoulderPitch"]
    assert "SpineBase" in JOINT_POINTS["single"]["LShoulderPitch"]


# ------------------------------------------------------------------------------ round trips


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


MARGIN = 0.05  # rad kept from the limits; also keeps |sin ElbowRoll| >= 0.08


def random_angles(rng: np.random.Generator, n: int) -> dict[str, np.ndarray]:
    out = {}
    for name in GALVVJ_JOINTS + ("HeadYaw", "HeadPitch"):
        low, high = nao_limits(name)
        out[name] = rng.uniform(low + MARGIN, high - MARGIN, n)
    return out


def random_shape(rng: np.random.Generator) -> BodyShape:
    base = BODY_SHAPES[str(rng.choice(list(BODY_SHAPES)))].scaled(float(rng.uniform(0.7, 1.3)))
    return BodyShape(**{**base.__dict__,
                        "shoulder_forward_m": float(rng.uniform(-0.04, 0.04)),
                        "shoulder_tilt_m": float(rng.uniform(-0.03, 0.03)),
                        "hip_forward_m": float(rng.uniform(-0.03, 0.03)),
                        "upper_arm_m": float(rng.uniform(0.2, 0.35)),
                        "thigh_m": float(rng.uniform(0.3, 0.5))})


def random_rigid(points: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    return points @ random_rotation(rng).T + rng.uniform(-3, 3, 3)


def test_round_trip_batch_recovers_every_angle():
    rng = np.random.default_rng(7)
    n = 4000
    truth = random_angles(rng, n)
    twist = rng.uniform(-0.4, 0.4, (n, 3))
    root_rotation = np.stack([random_rotation(rng) for _ in range(n)])
    points = pose_points(truth, random_shape(rng), torso_twist_rad=twist,
                         root_rotation=root_rotation, root_position_m=rng.uniform(-1, 1, (n, 3)))
    points = random_rigid(points, rng)
    # Independent random poses, one per frame: the plain per-frame formulas (no continuity).
    result = galvvj_angles(points, rules=PER_FRAME_RULES)
    for name in GALVVJ_JOINTS:
        np.testing.assert_allclose(result.angle(name), truth[name], rtol=0, atol=1e-9,
                                   err_msg=name)
    assert not result.degenerate[:, [CANONICAL_INDEX[j] for j in GALVVJ_JOINTS]].any()


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data(), seed=st.integers(0, 2**32 - 1))
def test_round_trip_single_pose_hypothesis(data, seed):
    rng = np.random.default_rng(seed)
    truth = {}
    for name in GALVVJ_JOINTS:
        low, high = nao_limits(name)
        truth[name] = data.draw(st.floats(low + MARGIN, high - MARGIN), label=name)
    twist = [data.draw(st.floats(-0.5, 0.5), label=f"twist{i}") for i in range(3)]
    points = pose_points(truth, random_shape(rng), torso_twist_rad=twist,
                         root_rotation=random_rotation(rng))
    result = galvvj_angles(random_rigid(points, rng), rules=PER_FRAME_RULES)
    for name, value in truth.items():
        assert result.angle(name)[0] == pytest.approx(value, abs=1e-9), name


def test_head_pitch_round_trip_without_yaw():
    rng = np.random.default_rng(3)
    n = 500
    pitch = rng.uniform(-0.6, 0.5, n)
    points = pose_points({"HeadPitch": pitch, "HeadYaw": np.zeros(n)}, "broad",
                         torso_twist_rad=rng.uniform(-0.3, 0.3, (n, 3)),
                         root_rotation=np.stack([random_rotation(rng) for _ in range(n)]))
    np.testing.assert_allclose(galvvj_angles(points).angle("HeadPitch"), pitch, atol=1e-9)


def test_invariant_to_camera_motion_and_body_scale():
    rng = np.random.default_rng(11)
    n = 300
    points = pose_points(random_angles(rng, n), "average",
                         torso_twist_rad=rng.uniform(-0.3, 0.3, (n, 3)))
    moved = random_rigid(points, rng)
    scaled = (points - points[:, :1]) * 1.7 + np.array([5.0, -2.0, 1.0])
    for torso in ("segmented", "single"):
        ref = galvvj_angles(points, torso=torso).angles_rad
        np.testing.assert_allclose(galvvj_angles(moved, torso=torso).angles_rad, ref, atol=1e-9)
        np.testing.assert_allclose(galvvj_angles(scaled, torso=torso).angles_rad, ref, atol=1e-9)
    # The world frame turns with the camera about its vertical only.
    turn = np.array([[math.cos(0.7), 0, math.sin(0.7)], [0, 1, 0], [-math.sin(0.7), 0,
                                                                     math.cos(0.7)]])
    np.testing.assert_allclose(galvvj_angles(points @ turn.T, torso="world").angles_rad,
                               galvvj_angles(points, torso="world").angles_rad, atol=1e-9)


def test_torso_variants_agree_on_a_rigid_torso_and_differ_on_a_twisted_one():
    rng = np.random.default_rng(5)
    n = 200
    rigid = BodyShape(**{**BODY_SHAPES["average"].__dict__, "shoulder_forward_m": 0.0,
                         "shoulder_tilt_m": 0.0, "hip_forward_m": 0.0})
    truth = random_angles(rng, n)
    points = pose_points(truth, rigid)  # upright, facing the level default camera, no twist
    results = {torso: galvvj_angles(points, torso=torso, rules=PER_FRAME_RULES)
               for torso in ("segmented", "single", "world")}
    for name in GALVVJ_JOINTS:
        for torso, result in results.items():
            np.testing.assert_allclose(result.angle(name), truth[name], atol=1e-9,
                                       err_msg=f"{torso} {name}")
    twisted = pose_points(truth, "average", torso_twist_rad=(0.3, 0.2, 0.0))
    err = {torso: max(np.max(np.abs(galvvj_angles(twisted, torso=torso,
                                                  rules=PER_FRAME_RULES).angle(j) - truth[j]))
                      for j in GALVVJ_JOINTS) for torso in ("segmented", "single", "world")}
    assert err["segmented"] < 1e-9
    assert err["single"] > 0.05 and err["world"] > 0.05


def test_frames_are_rotations_and_link_frames_follow_the_angles():
    rng = np.random.default_rng(2)
    n = 100
    truth = random_angles(rng, n)
    result = galvvj_angles(pose_points(truth, "tall", torso_twist_rad=(0.2, -0.1, 0.1)),
                           rules=PER_FRAME_RULES)
    eye = np.broadcast_to(np.eye(3), (n, 3, 3))
    for key, frame in result.frames.items():
        np.testing.assert_allclose(np.swapaxes(frame, 1, 2) @ frame, eye, atol=1e-12,
                                   err_msg=key)
        np.testing.assert_allclose(np.linalg.det(frame), 1.0, atol=1e-12, err_msg=key)
    # Upper-arm frame = upper-torso frame @ R_y(pitch) R_z(roll): its x axis is the upper arm.
    p, r = truth["LShoulderPitch"], truth["LShoulderRoll"]
    local_x = np.stack((np.cos(p) * np.cos(r), np.sin(r), -np.sin(p) * np.cos(r)), axis=1)
    np.testing.assert_allclose(result.frames["left_upper_arm"][:, :, 0],
                               np.einsum("nij,nj->ni", result.frames["left_upper"], local_x),
                               atol=1e-12)


# ------------------------------------------------------------------------------ mirror


def mirror(points: np.ndarray) -> np.ndarray:
    """Reflect through the camera's y-z plane (contains the vertical) and swap Left/Right."""
    reflected = points * np.array([-1.0, 1.0, 1.0])
    out = np.empty_like(points)
    for name in KINECT_JOINTS:
        out[:, JOINT_INDEX[MIRROR_JOINT[name]]] = reflected[:, JOINT_INDEX[name]]
    return out


@pytest.mark.parametrize("torso", ["segmented", "single", "world"])
def test_mirror_swaps_sides_keeps_pitch_negates_roll_and_yaw(torso):
    rng = np.random.default_rng(13)
    n = 300
    points = random_rigid(pose_points(random_angles(rng, n), "slim",
                                      torso_twist_rad=rng.uniform(-0.3, 0.3, (n, 3))), rng)
    original = galvvj_angles(points, torso=torso)
    mirrored = galvvj_angles(mirror(points), torso=torso)
    for name in GALVVJ_JOINTS:
        other = ("R" if name[0] == "L" else "L") + name[1:]
        sign = 1.0 if "Pitch" in name else -1.0  # roll and yaw joints: q_R = -q_L (§4.3)
        np.testing.assert_allclose(mirrored.angle(other), sign * original.angle(name),
                                   atol=1e-9, err_msg=name)
    np.testing.assert_allclose(mirrored.angle("HeadPitch"), original.angle("HeadPitch"),
                               atol=1e-9)


# ------------------------------------------------------------------------------ holds


def repeated(frames: list[np.ndarray]) -> np.ndarray:
    return np.concatenate(frames, axis=0)


def test_straight_arm_holds_elbow_yaw_without_nan():
    bent = manual_skeleton({"upper_arm_L": (1, 0, 0), "forearm_L": (0, 0, 1)})
    straight = manual_skeleton({"upper_arm_L": (1, 0, 0), "forearm_L": (1, 0, 0)})
    result = galvvj_angles(repeated([straight, bent, straight, straight, bent]))
    yaw, roll = (CANONICAL_INDEX[j] for j in ("LElbowYaw", "LElbowRoll"))
    assert not np.isnan(result.angles_rad).any()
    np.testing.assert_array_equal(result.degenerate[:, yaw], [True, False, True, True, False])
    # Before any well-defined value: the initial posture (0); then the last value, -pi/2.
    np.testing.assert_allclose(result.angles_rad[:, yaw], [0, -np.pi / 2, -np.pi / 2,
                                                           -np.pi / 2, -np.pi / 2], atol=1e-12)
    np.testing.assert_allclose(result.angles_rad[[0, 2, 3], roll], 0.0, atol=1e-12)
    assert not result.degenerate[:, roll].any()


def test_arm_along_pitch_axis_holds_shoulder_pitch():
    sideways = manual_skeleton({"upper_arm_L": (0, 1, 0)})
    forward = manual_skeleton({"upper_arm_L": (1, 0, 0)})
    result = galvvj_angles(repeated([sideways, forward, sideways]))
    pitch, roll = (CANONICAL_INDEX[j] for j in ("LShoulderPitch", "LShoulderRoll"))
    np.testing.assert_allclose(result.angles_rad[:, pitch], [np.pi / 2, 0.0, 0.0], atol=1e-12)
    np.testing.assert_array_equal(result.degenerate[:, pitch], [True, False, True])
    np.testing.assert_allclose(result.angles_rad[:, roll], [np.pi / 2, 0.0, np.pi / 2],
                               atol=1e-12)


def test_missing_wrist_is_held_and_flagged_in_map_session():
    rng = np.random.default_rng(4)
    n = 40
    truth = random_angles(rng, n)
    points = pose_points(truth, "average")
    state = np.full((n, 25), TrackingState.TRACKED, dtype=np.int8)
    wrist = JOINT_INDEX["WristRight"]
    points[10:15, wrist] = np.nan
    state[20:23, wrist] = TrackingState.NOT_TRACKED  # untracked but with numbers: not used
    session = make_session(points, joint_state=state)
    result = map_session(session, identity_robot(), PER_FRAME)
    assert not np.isnan(result.human_rad).any()
    names = list(result.joint_names)
    for joint in ("RElbowYaw", "RElbowRoll"):
        column = names.index(joint)
        for a, b in ((10, 15), (20, 23)):
            assert result.degenerate[a:b, column].all()
            np.testing.assert_allclose(result.human_rad[a:b, column], truth[joint][a - 1])
        assert not result.degenerate[:10, column].any()
        np.testing.assert_allclose(result.human_rad[:10, column], truth[joint][:10], atol=1e-9)
    shoulder = names.index("RShoulderPitch")
    np.testing.assert_allclose(result.human_rad[:, shoulder], truth["RShoulderPitch"],
                               atol=1e-9)
    expected_valid = np.ones(n, dtype=bool)
    expected_valid[10:15] = expected_valid[20:23] = False
    np.testing.assert_array_equal(result.valid, expected_valid)


def test_missing_torso_point_holds_both_arms_of_that_frame():
    rng = np.random.default_rng(8)
    truth = random_angles(rng, 6)
    points = pose_points(truth, "average")
    points[3, JOINT_INDEX["SpineShoulder"]] = np.nan
    # The paper's per-frame formulas: the upper torso frames are undefined, both arms held.
    result = galvvj_angles(points, rules=PER_FRAME_RULES)
    for side in "LR":
        for joint in ("ShoulderPitch", "ShoulderRoll", "ElbowYaw", "ElbowRoll"):
            column = CANONICAL_INDEX[side + joint]
            assert result.degenerate[3, column]
            assert result.angles_rad[3, column] == pytest.approx(truth[side + joint][2])
    assert not result.degenerate[3, CANONICAL_INDEX["LKneePitch"]]  # lower torso untouched
    assert np.isnan(result.frames["left_upper"][3]).all()
    # The torso template puts the missing point where the upper body's fitted shape has it:
    # exact on this rigid torso, so the arms are read as if nothing were missing.
    template = galvvj_angles(points, rules=AngleRules(ill_sin=0.0, well_sin=0.0))
    for side in "LR":
        for joint in ("ShoulderPitch", "ShoulderRoll", "ElbowYaw", "ElbowRoll"):
            assert template.angles_rad[3, CANONICAL_INDEX[side + joint]] == pytest.approx(
                truth[side + joint][3], abs=1e-9)


@pytest.mark.parametrize("policy", ["use", "hold"])
def test_inferred_points_used_and_flagged_or_held(policy):
    rng = np.random.default_rng(9)
    n = 20
    truth = random_angles(rng, n)
    state = np.full((n, 25), TrackingState.TRACKED, dtype=np.int8)
    state[5:9, JOINT_INDEX["KneeLeft"]] = TrackingState.INFERRED
    session = make_session(pose_points(truth, "short"), joint_state=state)
    config = Config(mapping=MappingConfig(inferred_policy=policy, temporal_filter="none"))
    result = map_session(session, identity_robot(), config)
    names = list(result.joint_names)
    hip = names.index("LHipPitch")
    if policy == "use":
        np.testing.assert_allclose(result.human_rad[:, hip], truth["LHipPitch"], atol=1e-9)
        assert result.inferred[5:9, hip].all() and not result.inferred[:5, hip].any()
        assert not result.degenerate[:, hip].any()
        assert result.valid.all()
    else:
        np.testing.assert_allclose(result.human_rad[5:9, hip], truth["LHipPitch"][4])
        assert result.degenerate[5:9, hip].all() and not result.inferred.any()
        assert not result.valid[5:9].any() and result.valid[9:].all()
    assert not result.inferred[:, names.index("RHipPitch")].any()


@pytest.mark.parametrize("torso", ["segmented", "single", "world"])
def test_the_frame_mapper_gives_the_batch_targets(torso, nao):
    # A noisy shipped session (inferred, lost and leaping points, face angles, hand states)
    # fed one frame at a time gives map_session's targets, to the last bit.
    from imitate_eval.ingest import read_session

    session = read_session(REPO / "datasets" / "synthetic" / "wave_short.parquet")
    batch = map_session(session, nao, torso=torso)
    mapper = FrameMapper(nao, torso=torso)
    assert mapper.joint_names == batch.joint_names
    for _ in range(2):                # reset() starts afresh
        frames = np.stack([
            mapper.map_frame(session.points_m[i], session.time_s[i],
                             joint_state=session.joint_state[i],
                             hand_state=session.hand_state[i],
                             face_angles_rad=session.face_angles_rad[i])
            for i in range(session.n_frames)])
        np.testing.assert_array_equal(frames, batch.target_rad)
        mapper.reset()


def test_the_frame_mapper_without_states_or_face(nao):
    session = make_session(pose_points(random_angles(np.random.default_rng(3), 40), "tall"))
    batch = map_session(session, nao)
    mapper = FrameMapper(nao)
    frames = np.stack([mapper.map_frame(session.points_m[i], session.time_s[i])
                       for i in range(session.n_frames)])
    np.testing.assert_array_equal(frames, batch.target_rad)


# ------------------------------------------------------------------------------ head, hands


def test_head_from_face_angles_with_nao_signs_and_holds():
    n = 4
    face = np.array([[0.2, 0.5, 0.0], [np.nan, np.nan, np.nan], [-0.1, -0.3, 0.1],
                     [0.0, 0.0, 0.0]])  # pitch, yaw, roll
    session = make_session(np.repeat(manual_skeleton(), n, axis=0), face_angles_rad=face)
    result = map_session(session, identity_robot())
    names = list(result.joint_names)
    yaw, pitch = names.index("HeadYaw"), names.index("HeadPitch")
    np.testing.assert_allclose(result.human_rad[:, yaw], [0.5, 0.5, -0.3, 0.0])
    np.testing.assert_allclose(result.human_rad[:, pitch], [-0.2, -0.2, 0.1, 0.0])  # chin up
    np.testing.assert_array_equal(result.degenerate[:, yaw], [False, True, False, False])
    np.testing.assert_array_equal(result.valid, [True, False, True, True])


def test_head_without_face_angles_uses_the_neck_head_vector():
    points = manual_skeleton({"head": unit(math.sin(-0.25), 0, math.cos(-0.25))})
    result = map_session(make_session(points), identity_robot())
    names = list(result.joint_names)
    assert result.human_rad[0, names.index("HeadPitch")] == pytest.approx(-0.25, abs=1e-12)
    assert result.human_rad[0, names.index("HeadYaw")] == 0.0


def test_hand_states_open_closed_and_keep_last():
    U, NT, OP, C, L = (HandState.UNKNOWN, HandState.NOT_TRACKED, HandState.OPEN,
                       HandState.CLOSED, HandState.LASSO)
    left = [U, OP, L, C, NT, OP, U]
    right = [C, U, OP, OP, L, C, C]
    opening, held = hand_openings(np.column_stack((left, right)))
    np.testing.assert_array_equal(opening[:, 0], [0, 1, 1, 0, 0, 1, 1])
    np.testing.assert_array_equal(opening[:, 1], [0, 0, 1, 1, 1, 0, 0])
    np.testing.assert_array_equal(held[:, 0], [True, False, True, False, True, False, True])
    session = make_session(np.repeat(manual_skeleton(), 7, axis=0),
                           hand_state=np.column_stack((left, right)))
    result = map_session(session, identity_robot())
    np.testing.assert_array_equal(result.human_rad[:, list(result.joint_names).index("RHand")],
                                  [0, 0, 1, 1, 1, 0, 0])
    assert result.valid.all()  # keeping the last hand state is the paper's rule, not a fault


# ------------------------------------------------------------------------------ robot side


def test_conversion_through_canonical_and_clamping():
    rng = np.random.default_rng(12)
    n = 50
    truth = random_angles(rng, n)
    truth["LShoulderRoll"] = np.linspace(-0.3, 1.3, n)
    robot = SimpleNamespace(joint_names=("J_pitch", "J_roll"), lower_rad=np.array([-1.0, 0.0]),
                            upper_rad=np.array([1.0, 1.0]),
                            canonical={"LShoulderPitch": ("J_pitch", -1.0, 0.5),
                                       "LShoulderRoll": ("J_roll", 1.0, 0.0)})
    result = map_session(make_session(pose_points(truth, "average")), robot, PER_FRAME)
    assert result.joint_names == ("J_pitch", "J_roll")
    np.testing.assert_allclose(result.human_rad[:, 0], -truth["LShoulderPitch"] + 0.5, atol=1e-9)
    np.testing.assert_allclose(result.target_rad[:, 0],
                               np.clip(-truth["LShoulderPitch"] + 0.5, -1, 1), atol=1e-9)
    np.testing.assert_allclose(result.human_rad[:, 1], truth["LShoulderRoll"], atol=1e-9)
    np.testing.assert_allclose(result.target_rad[:, 1], np.clip(truth["LShoulderRoll"], 0, 1),
                               atol=1e-9)


@pytest.fixture(scope="module")
def nao():
    from imitate_eval.robot import load_robot

    return load_robot("nao")


def test_nao_targets_clamped_to_documented_limits(nao):
    rng = np.random.default_rng(14)
    n = 30
    truth = random_angles(rng, n)
    truth["LShoulderRoll"] = np.full(n, 1.45)   # beyond NAO's 1.3265 (76 deg, facts §1.3)
    truth["RElbowRoll"] = np.full(n, 0.01)      # inside 2 deg of straight: below 0.0349
    result = map_session(make_session(pose_points(truth, "average")), nao)
    names = list(result.joint_names)
    assert set(names) == set(CANONICAL_JOINTS)
    roll, elbow = names.index("LShoulderRoll"), names.index("RElbowRoll")
    np.testing.assert_allclose(result.human_rad[:, roll], 1.45, atol=1e-9)
    np.testing.assert_allclose(result.target_rad[:, roll], 1.32645, atol=1e-4)
    np.testing.assert_allclose(result.human_rad[:, elbow], 0.01, atol=1e-9)
    np.testing.assert_allclose(result.target_rad[:, elbow], 0.0349066, atol=1e-4)
    lower = np.asarray(nao.lower_rad)[[nao.joint_names.index(j) for j in names]]
    upper = np.asarray(nao.upper_rad)[[nao.joint_names.index(j) for j in names]]
    assert np.all(result.target_rad >= lower) and np.all(result.target_rad <= upper)


def test_empty_session_maps_to_empty_arrays():
    result = map_session(make_session(np.zeros((0, 25, 3))), identity_robot())
    assert result.human_rad.shape == (0, len(CANONICAL_JOINTS))
    assert result.valid.shape == (0,)


# ------------------------------------------------------------------------------ real data


def real_recordings() -> list[Path]:
    root = SHARED_DIR / "datasets" / "kinect-v2"
    if not root.is_dir():
        return []
    return sorted(p for p in root.rglob("*") if p.suffix in (".csv", ".json"))


@pytest.mark.parametrize("path", real_recordings() or [None], ids=lambda p: getattr(p, "name",
                                                                                      "absent"))
def test_no_nan_on_real_recordings(path):
    if path is None:
        pytest.skip(f"real recordings not found under {SHARED_DIR / 'datasets'}")
    from imitate_eval import importers

    session = importers.import_recording(path)
    for torso in ("segmented", "single", "world"):
        result = map_session(session, identity_robot(), torso=torso)
        assert result.human_rad.shape == (session.n_frames, len(CANONICAL_JOINTS))
        assert np.isfinite(result.human_rad).all(), (path.name, torso)
        assert np.isfinite(result.target_rad).all()
