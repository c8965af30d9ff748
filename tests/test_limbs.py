"""GA-LVVJ on a robot's own axes (limbs.py, limb_kernels.py) against NAO's own formulas.

NAO's description must give NAO's formulas: the generic path on NAO (the one every run takes)
is compared with ``mapping_kernels``' NAO-specific step, kept as the reference, to 1e-12 on
random poses across NAO's limits (non-rigid torso, random body orientation and shape), on a noisy
synthetic session with every continuity rule on, and through the whole robot side (targets).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from imitate_eval import limb_kernels as lk
from imitate_eval.config import Config, MappingConfig
from imitate_eval.errors import RobotModelError
from imitate_eval.limbs import pair_constants
from imitate_eval.mapping import (
    CANONICAL_JOINTS,
    PER_FRAME_RULES,
    AngleRules,
    FrameMapper,
    galvvj_angles,
    map_session,
)
from imitate_eval.robot import load_robot
from imitate_eval.robot_description import ROLES
from imitate_eval.synth import pose_points, synthesize
from test_mapping import random_angles, random_rigid, random_rotation, random_shape


@pytest.fixture(scope="module")
def nao():
    return load_robot("nao")


def nao_poses(seed: int, n: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    truth = random_angles(rng, n)
    twist = rng.uniform(-0.4, 0.4, (n, 3))
    rotation = np.stack([random_rotation(rng) for _ in range(n)])
    points = pose_points(truth, random_shape(rng), torso_twist_rad=twist, root_rotation=rotation,
                         root_position_m=rng.uniform(-1, 1, (n, 3)))
    return random_rigid(points, rng)


def compare(generic, legacy, atol=1e-12):
    k = len(CANONICAL_JOINTS)
    assert generic.joint_names[:k] == CANONICAL_JOINTS
    np.testing.assert_allclose(generic.angles_rad[:, :k], legacy.angles_rad, atol=atol, rtol=0)
    np.testing.assert_allclose(generic.weight[:, :k], legacy.weight, atol=atol, rtol=0)
    np.testing.assert_array_equal(generic.degenerate[:, :k], legacy.degenerate)
    for key, frames in legacy.frames.items():
        np.testing.assert_allclose(generic.frames[key], frames, atol=atol, rtol=0, err_msg=key)
    # NAO has no role beyond its own joints: the extra slots stay 0.
    assert not generic.angles_rad[:, k:].any()


def test_generic_path_on_nao_gives_naos_formulas_on_random_poses(nao):
    points = nao_poses(11, 3000)
    for rules in (PER_FRAME_RULES, AngleRules()):
        compare(galvvj_angles(points, rules=rules, robot=nao),
                galvvj_angles(points, rules=rules))


def test_generic_path_on_nao_gives_naos_formulas_on_a_noisy_session(nao):
    session = synthesize("walk", "tall", seed=5).session
    points = np.where(session.tracked[..., None], session.points_m, np.nan)
    for torso in ("segmented", "single", "world"):
        compare(galvvj_angles(points, torso=torso, time_s=session.time_s, robot=nao),
                galvvj_angles(points, torso=torso, time_s=session.time_s))


def test_generic_targets_on_nao_are_the_canonical_ones(nao):
    session = synthesize("experiment1", "short", seed=2).session
    legacy_nao = load_robot("nao")
    legacy_nao.structure = None      # the canonical NAO path (mapping_kernels.map_batch)
    for config in (Config(), Config(mapping=MappingConfig(temporal_filter="none"))):
        a, b = map_session(session, nao, config), map_session(session, legacy_nao, config)
        assert a.joint_names == b.joint_names
        np.testing.assert_allclose(a.target_rad, b.target_rad, atol=1e-12, rtol=0)
        np.testing.assert_allclose(a.human_rad, b.human_rad, atol=1e-12, rtol=0)
        for field in ("degenerate", "inferred", "valid", "ill_conditioned", "jump_limited"):
            np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=field)


def test_the_frame_mapper_on_robot_axes_gives_the_batch_targets():
    romeo = load_robot("romeo")
    session = synthesize("wave", "broad", seed=4).session
    batch = map_session(session, romeo)
    mapper = FrameMapper(romeo)
    state = np.where(session.tracked, 2, 0)
    rows = [mapper.map_frame(session.points_m[k], session.time_s[k], joint_state=state[k],
                             hand_state=session.hand_state[k],
                             face_angles_rad=session.face_angles_rad[k])
            for k in range(session.n_frames)]
    np.testing.assert_array_equal(np.array(rows), batch.target_rad)


# ----------------------------------------------------------------------------- primitives

def rotation(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("perpendicular", [True, False])
def test_a_pair_inverts_two_rotations(seed, perpendicular):
    rng = np.random.default_rng(seed)
    a1 = rng.normal(size=3)
    a1 /= np.linalg.norm(a1)
    a2 = np.cross(a1, rng.normal(size=3))
    a2 /= np.linalg.norm(a2)
    d = np.cross(a2, rng.normal(size=3))      # the link perpendicular to the second axis
    d /= np.linalg.norm(d)
    if not perpendicular:   # tilted axes (Romeo's shoulder): the acos form, limited reach
        a2 = a2 + 0.3 * a1
        a2 /= np.linalg.norm(a2)
        d = d + 0.2 * a2
        d /= np.linalg.norm(d)
    lower, upper = sorted(rng.uniform(-3.0, 3.0, 2))
    row = pair_constants(a1, a2, d, lower, upper)
    assert row[4] == (1.0 if perpendicular else 0.0)
    phi, sigma = row[2], row[3]
    # The branch holds the middle of the limits: t2 = phi + sigma delta, delta in [0, pi].
    middle = 0.5 * (lower + upper)
    assert 0.0 <= sigma * np.angle(np.exp(1j * (middle - phi))) <= np.pi
    for t1 in rng.uniform(-3.0, 3.0, 20):
        t2 = phi + sigma * rng.uniform(0.1, np.pi - 0.1)
        u = rotation(a1, t1) @ rotation(a2, t2) @ d
        r1, r2, sine = lk.pair(tuple(a1), tuple(a2), tuple(d), row, 0, tuple(u))
        if sine < 0.05:
            continue
        atol = 1e-12 if perpendicular else 1e-7     # acos near its ends loses digits
        np.testing.assert_allclose(rotation(a1, r1) @ rotation(a2, r2) @ d, u, atol=atol)
        assert abs(np.angle(np.exp(1j * (r2 - t2)))) < 1e3 * atol
        assert abs(np.angle(np.exp(1j * (r1 - t1)))) < 1e3 * atol


def test_euler_decomposition_on_three_axes():
    rng = np.random.default_rng(3)
    e1, e2, e3 = np.eye(3)[[2, 0, 1]]      # yaw, roll, pitch (Talos's hips)
    row = pair_constants(e1, e2, e3, -0.5, 0.5)
    v3 = np.array([1.0, 0.0, 0.0])
    for _ in range(50):
        t = rng.uniform([-1.5, -1.0, -2.0], [1.5, 1.0, 0.5])
        R = rotation(e1, t[0]) @ rotation(e2, t[1]) @ rotation(e3, t[2])
        got = lk.euler3(tuple(e1), tuple(e2), tuple(e3), row, 0, tuple(v3), tuple(R @ e3),
                        tuple(R @ v3))
        np.testing.assert_allclose(got, t, atol=1e-12)


def test_every_role_slot_is_the_roles_position():
    assert len(ROLES) == lk.N_ROLES
    assert ROLES[:len(CANONICAL_JOINTS)] == CANONICAL_JOINTS


def test_a_structure_the_mapping_cannot_handle_is_named(tmp_path, nao):
    # NAO's ElbowYaw given as the upper arm's twist, but the roles put ShoulderRoll after it.
    description = nao.description
    roles = dict(description.roles)
    roles["LShoulderRoll"], roles["LElbowYaw"] = roles["LElbowYaw"], roles["LShoulderRoll"]
    from imitate_eval.robot import Robot

    with pytest.raises(RobotModelError) as info:
        Robot(dataclasses.replace(description, roles=roles, source=tmp_path / "mine.toml"))
    message = str(info.value)
    assert "\n" not in message and "LElbowYaw" in message and "between" in message
