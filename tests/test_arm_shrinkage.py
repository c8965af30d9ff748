"""The arm shrinkage (``[mapping] arm_shrinkage``, ``mapping_kernels._arm_shrinkage``).

Each arm bone's direction in its upper-torso frame is shrunk towards its running mean by
S / (S + C), C the point noise its bone's length residuals measure, by at most
``arm_shrinkage_max_sd`` noise deviations. Expected values: the ground truth the demonstrator was
posed with, the noise the test put on the points, a hand calculation of the rule, and the
mapping with the step switched off.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from imitate_eval import mapping_kernels as kernels
from imitate_eval.config import Config, MappingConfig
from imitate_eval.mapping import AngleRules, _initial_angles, map_session
from imitate_eval.robot import load_robot
from imitate_eval.session import make_session
from imitate_eval.skeleton import JOINT_INDEX
from imitate_eval.synth import pose_points, synthesize

OFF = Config(mapping=MappingConfig(arm_shrinkage=False))
ARM_JOINTS = tuple(side + joint for side in "LR"
                   for joint in ("ShoulderPitch", "ShoulderRoll", "ElbowYaw", "ElbowRoll"))
ARM_POINTS = [JOINT_INDEX[f"{name}{side}"] for side in ("Left", "Right")
              for name in ("Elbow", "Wrist")]


@pytest.fixture(scope="module")
def nao():
    return load_robot("nao")


def _errors(session, result) -> dict[str, np.ndarray]:
    names = list(result.joint_names)
    return {j: np.abs(result.target_rad[:, names.index(j)] - session.truth_rad[j])
            for j in ARM_JOINTS}


@pytest.mark.parametrize("program,shape", [("experiment1", "average"), ("wave", "tall")])
def test_noise_free_motion_is_left_exactly_as_it_is(nao, program, shape):
    # No bone length changes, so no noise is measured and nothing is shrunk: bit for bit the
    # mapping without the step.
    session = synthesize(program, shape, noise=False).session
    on, off = map_session(session, nao), map_session(session, nao, OFF)
    assert np.array_equal(on.target_rad, off.target_rad)


def _held_arms(seed: int, sigma_m: float, n: int = 150):
    """A demonstrator holding a pose for ``n`` frames, white noise of ``sigma_m`` per
    coordinate on elbows and wrists."""
    truth = {"LShoulderPitch": 0.6, "LShoulderRoll": 0.5, "LElbowYaw": -0.8,
             "LElbowRoll": -0.9, "RShoulderPitch": 0.9, "RShoulderRoll": -0.4,
             "RElbowYaw": 1.1, "RElbowRoll": 0.7}
    points = pose_points({j: np.full(n, v) for j, v in truth.items()}, "average")
    rng = np.random.default_rng(seed)
    points[:, ARM_POINTS] += rng.normal(scale=sigma_m, size=(n, len(ARM_POINTS), 3))
    return make_session(points, time_s=np.arange(n) / 30.0,
                        truth_rad={j: np.full(n, v) for j, v in truth.items()})


def test_a_held_arm_under_noise_is_recovered_closer_to_the_truth(nao):
    # Noise that a held pose does not explain: after the first second (the running mean and
    # variance settle), every arm angle's error is well below the unshrunk one.
    session = _held_arms(seed=3, sigma_m=0.008)
    shrunk, plain = _errors(session, map_session(session, nao)), \
        _errors(session, map_session(session, nao, OFF))
    for joint in ARM_JOINTS:
        assert shrunk[joint][30:].mean() < 0.6 * plain[joint][30:].mean(), joint


def test_the_noise_estimate_is_the_points_noise(nao):
    # The elbow and wrist carry sigma per coordinate, the shoulder none: the length residuals'
    # robust variance estimates sigma^2 (upper arm) and 2 sigma^2 (forearm), within the
    # sampling error of 600 frames and the winsorisation's small bias.
    sigma = 0.01
    session = _held_arms(seed=5, sigma_m=sigma, n=600)
    params = AngleRules().params()
    state = kernels.initial_state(_initial_angles())
    scratch = np.empty((50, 3))
    for k in range(len(session.time_s)):
        kernels.step_points(session.points_m[k], session.time_s[k], kernels.SEGMENTED, params,
                            state, scratch)
    for arm in range(2):
        sh = state[kernels.S_ARM_SHRINK + kernels.ARM_SHRINK_STATE * arm:]
        assert sh[3] == pytest.approx(sigma ** 2, rel=0.25), arm
        assert sh[4] == pytest.approx(2 * sigma ** 2, rel=0.25), arm


def test_one_component_by_hand():
    # Mean 0.1, variance 0.02, noise's mean 0.015 (stats before the update), c = 0.01:
    # after the update with alpha = 0.5 the hand calculation gives the value below.
    d, alpha, c = (0.4, 0.0, 0.0), 0.5, 0.01
    st = np.array([0.1, 0.0, 0.0, 0.02, 0.0, 0.0, 0.015])
    mean = 0.1 + 0.5 * 0.3
    var = 0.5 * (0.02 + 0.5 * 0.09)
    w = (var - 0.015) / (var - 0.015 + c)
    for max_sd, expected in ((100.0, mean + w * (0.4 - mean)),
                             (0.5, 0.4 - 0.5 * math.sqrt(c))):   # the pull at its bound
        s = st.copy()
        value, weight = kernels._shrunk_component(d, s, 0, alpha, c, max_sd)
        assert value == pytest.approx(expected, abs=1e-15)
        assert weight == pytest.approx(w, abs=1e-15)
        assert s[0] == pytest.approx(mean) and s[3] == pytest.approx(var)


def test_fresh_noise_seeds_lower_the_elbow_yaw_error_with_little_lag(nao):
    # Sessions the defaults were not chosen on (other seeds than datasets/synthetic): the
    # ElbowYaw error falls, and the lag the step adds (the regression of its change to the
    # targets on the true angular velocity, over the frames moving faster than 0.2 rad/s of
    # all three sessions: a lag L changes a target by -L times the velocity) is below a frame.
    change, speed = {j: [] for j in ARM_JOINTS}, {j: [] for j in ARM_JOINTS}
    for program, seed in (("wave", 41), ("walk", 42), ("experiment1", 43)):
        session = synthesize(program, "average", seed=seed).session
        on, off = map_session(session, nao), map_session(session, nao, OFF)
        names = list(on.joint_names)
        for side in "LR":
            j = names.index(side + "ElbowYaw")
            truth = session.truth_rad[side + "ElbowYaw"]
            e_on = np.abs(on.target_rad[45:, j] - truth[45:]).mean()
            e_off = np.abs(off.target_rad[45:, j] - truth[45:]).mean()
            assert e_on < e_off, (program, side)
        for joint in ARM_JOINTS:
            v = np.gradient(session.truth_rad[joint], session.time_s)
            moving = (np.abs(v) > 0.2) & (np.arange(len(v)) >= 45)
            change[joint].append((on.target_rad - off.target_rad)[moving, names.index(joint)])
            speed[joint].append(v[moving])
    for joint in ARM_JOINTS:
        c, v = np.concatenate(change[joint]), np.concatenate(speed[joint])
        assert v.size > 30, joint
        lag_s = -np.sum(c * v) / np.sum(v * v)
        assert abs(lag_s) < 1.0 / 30, (joint, lag_s)
