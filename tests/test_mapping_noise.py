"""GA-LVVJ's estimation under noise: the limb fit, the off switch, smooth noise-free motion.

Expected values come from the ground truth the synthetic demonstrator was posed with, from an
independent least-squares solver (scipy) for the limb fit, and from the per-frame formulas.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import minimize

from imitate_eval import mapping_kernels as kernels
from imitate_eval.config import Config, MappingConfig
from imitate_eval.mapping import AngleRules, _initial_angles, map_session
from imitate_eval.robot import load_robot
from imitate_eval.session import make_session
from imitate_eval.skeleton import JOINT_INDEX
from imitate_eval.synth import pose_points, synthesize
from test_mapping import MARGIN, nao_limits, random_rigid, random_rotation, random_shape

NONE = Config(mapping=MappingConfig(temporal_filter="none"))
NO_AXIS = (np.nan, np.nan, np.nan)   # no lower-torso axis: the arms do not use it
ARM = ("ShoulderPitch", "ShoulderRoll", "ElbowYaw", "ElbowRoll")
LEG = ("HipRoll", "HipPitch", "KneePitch")


@pytest.fixture(scope="module")
def nao():
    return load_robot("nao")


def truth_errors(session, result, robot) -> dict[str, np.ndarray]:
    """``|target - true|`` per joint with ground truth, the truth clamped to the limits."""
    names = list(result.joint_names)
    out = {}
    for joint, truth in session.truth_rad.items():
        if joint in names:
            j = robot.joint_names.index(joint)
            clamped = np.clip(truth, robot.lower_rad[j], robot.upper_rad[j])
            out[joint] = np.abs(result.target_rad[:, names.index(joint)] - clamped)
    return out


def test_none_switches_every_filter_off_and_independent_poses_stay_exact(nao):
    # Independent random poses, one per frame, a new body shape for the whole run: with
    # temporal_filter = "none" no template, limb fit or continuity rule runs.
    rng = np.random.default_rng(21)
    n = 600
    truth = {}
    for side in "LR":
        for joint in ARM + LEG:
            low, high = nao_limits(side + joint)
            truth[side + joint] = rng.uniform(low + MARGIN, high - MARGIN, n)
    points = pose_points(truth, random_shape(rng), torso_twist_rad=rng.uniform(-0.4, 0.4, (n, 3)),
                         root_rotation=np.stack([random_rotation(rng) for _ in range(n)]))
    session = make_session(random_rigid(points, rng), truth_rad=truth)
    errors = truth_errors(session, map_session(session, nao, NONE), nao)
    assert set(errors) == set(truth)
    for joint, error in errors.items():
        assert error.max() < 1e-9, joint


@pytest.mark.parametrize("program,shape", [("experiment1", "average"), ("wave", "tall"),
                                           ("walk", "short")])
def test_default_settings_recover_smooth_noise_free_motion(nao, program, shape):
    # The criterion: with the default filters, motion as people make it (the synthetic
    # programs, noise off) is recovered within 0.01 rad mean and 0.05 rad max on every joint.
    session = synthesize(program, shape, noise=False).session
    errors = truth_errors(session, map_session(session, nao), nao)
    assert len(errors) >= 14
    for joint, error in errors.items():
        assert error.mean() < 0.01, joint
        assert error.max() < 0.05, joint


def _chain_state(lengths: tuple[float, float]) -> np.ndarray:
    """A kernel state whose left arm has seen its bones at ``lengths`` many times."""
    state = kernels.initial_state(_initial_angles())
    base = kernels.S_LIMB
    state[base:base + kernels.LIMB_STATE] = (1e6, 0.0, *lengths, *lengths)
    return state


def _frame(shoulder, elbow, wrist) -> np.ndarray:
    p = np.full((25, 3), np.nan)
    p[JOINT_INDEX["ShoulderLeft"]] = shoulder
    p[JOINT_INDEX["ElbowLeft"]] = elbow
    p[JOINT_INDEX["WristLeft"]] = wrist
    return p


def test_the_limb_fit_is_the_least_squares_chain_at_the_bone_lengths():
    rng = np.random.default_rng(5)
    params = AngleRules(limb_anchor=False).params()
    for _ in range(20):
        a, b = rng.uniform(0.2, 0.32), rng.uniform(0.18, 0.3)
        shoulder = rng.normal(size=3)
        elbow = shoulder + a * _unit(rng.normal(size=3))
        wrist = elbow + b * _unit(rng.normal(size=3))
        measured_e = elbow + rng.normal(scale=0.012, size=3)
        measured_w = wrist + rng.normal(scale=0.012, size=3)
        p = _frame(shoulder, measured_e, measured_w)
        out = np.empty_like(p)
        fitted = kernels._limb_points(p, p, 1.0 / 30, kernels.SEGMENTED, params,
                                      _chain_state((a, b)), out, NO_AXIS, NO_AXIS)
        e, w = fitted[JOINT_INDEX["ElbowLeft"]], fitted[JOINT_INDEX["WristLeft"]]
        # The running lengths took this frame's share: an exponential memory of limb_tau_s.
        dt = 1.0 / 30
        beta = dt / (AngleRules().limb_tau_s + dt)
        a_now = a + beta * (np.linalg.norm(measured_e - shoulder) - a)
        b_now = b + beta * (np.linalg.norm(measured_w - measured_e) - b)
        assert np.linalg.norm(e - shoulder) == pytest.approx(a_now, abs=1e-12)
        assert np.linalg.norm(w - e) == pytest.approx(b_now, abs=1e-12)
        # The same problem by a general constrained solver.
        solved = _least_squares_chain(shoulder, measured_e, measured_w, a_now, b_now)
        np.testing.assert_allclose(np.concatenate([e, w]), solved.x, atol=1e-7)
        ours = np.sum((e - measured_e) ** 2) + np.sum((w - measured_w) ** 2)
        assert ours <= solved.fun + 1e-15


def _least_squares_chain(root, mid, end, a, b):
    """``min |m - mid|^2 + |e - end|^2`` with ``|m - root| = a``, ``|e - m| = b`` (SLSQP)."""
    def cost(x):
        return np.sum((x[:3] - mid) ** 2) + np.sum((x[3:] - end) ** 2)

    constraints = [{"type": "eq", "fun": lambda x: np.linalg.norm(x[:3] - root) - a},
                   {"type": "eq", "fun": lambda x: np.linalg.norm(x[3:] - x[:3]) - b}]
    return minimize(cost, np.concatenate([mid, end]), method="SLSQP", constraints=constraints,
                    options={"ftol": 1e-15, "maxiter": 500})


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def test_the_template_rotation_is_the_nearest_proper_rotation():
    # The torso template's fit takes the rotation nearest the cross-covariance M (Kabsch's
    # problem) from Horn's quaternion; the independent answer is SVD's U diag(1, 1, det) V^T.
    # M is the fit's warm-started matrix: a turn since the last frame (small, where Newton's
    # iteration starts from the trace, or any) times a symmetric positive (semi)definite shape,
    # some nearly flat or of rank 2, some with a negative determinant.
    rng = np.random.default_rng(11)
    declined = 0
    for k in range(400):
        far = k % 4 == 0
        turn = random_rotation(rng) if far else _small_turn(rng, 0.3)
        shape = rng.normal(size=(3, 3))
        shape = shape @ shape.T
        if k % 3 == 0:
            shape[2, :] *= 1e-3
            shape[:, 2] *= 1e-3
        if k % 5 == 0:
            shape = np.diag([1.0, -0.5, 0.2]) @ shape    # det < 0: no proper polar factor
        m = turn @ shape * rng.uniform(0.01, 10.0)
        u, s, vt = np.linalg.svd(m)
        d = np.sign(np.linalg.det(u @ vt))
        nearest = u @ np.diag([1.0, 1.0, d]) @ vt
        r = np.full(9, np.nan)
        if not kernels._horn_rotation(tuple(m.ravel()), r):
            # Only where the quaternion's scalar part is small (a turn of more than 120
            # degrees): the first column of the adjugate would lose digits; SVD decides.
            assert far or d < 0.0
            assert np.trace(nearest) < 4.0 * kernels.HORN_MIN_W ** 2 - 1.0 + 1e-9
            declined += 1
            continue
        gap = (s[1] + d * s[2]) / s[0]      # the problem's own condition: error ~ eps / gap
        np.testing.assert_allclose(r.reshape(3, 3), nearest, atol=1e-14 / gap)
    assert declined > 0


def _small_turn(rng: np.random.Generator, sd_rad: float) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(rng.normal(scale=sd_rad, size=3)).as_matrix()


def test_the_limb_fit_leaves_an_ideal_chain_where_it_is():
    rng = np.random.default_rng(8)
    params = AngleRules().params()
    state = kernels.initial_state(_initial_angles())
    shoulder = np.array([0.1, 0.2, 2.0])
    for k in range(50):
        elbow = shoulder + 0.27 * _unit(rng.normal(size=3))
        wrist = elbow + 0.24 * _unit(rng.normal(size=3))
        p = _frame(shoulder, elbow, wrist)
        fitted = kernels._limb_points(p, p, k / 30, kernels.SEGMENTED, params, state,
                                      np.empty_like(p), NO_AXIS, NO_AXIS)
        np.testing.assert_allclose(fitted[JOINT_INDEX["ElbowLeft"]], elbow, atol=1e-14)
        np.testing.assert_allclose(fitted[JOINT_INDEX["WristLeft"]], wrist, atol=1e-14)


def test_a_leaping_elbow_is_left_out_and_its_angles_held(nao):
    session = synthesize("experiment1", "average", noise=False).session
    k = 100
    points = session.points_m.copy()
    elbow, shoulder = JOINT_INDEX["ElbowRight"], JOINT_INDEX["ShoulderRight"]
    along = _unit(points[k, elbow] - points[k, shoulder])
    across = _unit(np.cross(along, [0.3, 1.0, 0.2]))
    points[k, elbow] += 0.12 * along + 0.08 * across   # a leap: the upper arm 12 cm longer
    leapt = make_session(points, time_s=session.time_s, truth_rad=session.truth_rad)
    result = map_session(leapt, nao)
    names = list(result.joint_names)
    plain = map_session(leapt, nao, Config(mapping=MappingConfig(limb_fit=False)))
    for joint in ("RShoulderPitch", "RShoulderRoll", "RElbowRoll"):
        c = names.index(joint)
        assert result.target_rad[k, c] == result.target_rad[k - 1, c], joint
        assert result.degenerate[k, c], joint
        assert abs(plain.target_rad[k, c] - plain.target_rad[k - 1, c]) > 0.02, joint
    # The frames after it are exact again.
    errors = truth_errors(leapt, result, nao)
    assert max(float(errors[side + j][k + 1:].max()) for side in "LR" for j in ARM + LEG) < 1e-5
