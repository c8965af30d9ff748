"""The closed-loop quasi-static simulation: tracking, balance, contacts, mode transitions, walks.

Expected values are set by hand (targets, planned step lengths and turns), measured with the
robot's own forward kinematics on the simulated configurations (sole poses, COM), or checked
against Clarabel on the QP of the final state (optimality of a constrained posture).
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

import imitate_eval.balance as balance
import imitate_eval.contacts as contacts_module
from imitate_eval.balance import build_qp, solve_qp, support_polygon
from imitate_eval.balance_tasks import JointLimits, imitation_tasks, support_constraints
from imitate_eval.config import Config
from imitate_eval.errors import SessionInputError, SolverError
from imitate_eval.kinematics import KinematicsEvaluator
from imitate_eval.mapping import MappingResult
from imitate_eval.modes import STEP_COLUMNS, WALK_COMMAND_COLUMNS, ModePlan
from imitate_eval.robot import load_robot
from imitate_eval.simulate import FALLBACK_COLUMNS, MODES, Fallback, prepare, simulate

CFG = Config().balance
FPS = 30.0
SIDES = ("left", "right")


@pytest.fixture(scope="module")
def nao():
    return load_robot("nao")


def _mapping(robot, targets: np.ndarray) -> MappingResult:
    n = len(targets)
    return MappingResult(joint_names=tuple(robot.joint_names), human_rad=targets,
                         target_rad=targets, degenerate=np.zeros(targets.shape, bool),
                         inferred=np.zeros(targets.shape, bool), valid=np.ones(n, bool),
                         mapping_us_per_frame=0.0)


def _plan(n: int, support=None, legs=None, walking=None, steps=None) -> ModePlan:
    return ModePlan(
        motion_loop=np.arange(n), locomotion_loop_start=np.zeros(n, bool),
        foot_height_diff_m=np.zeros(n),
        requested_support=np.array(["both"] * n if support is None else support, dtype=object),
        leg_imitation=np.zeros(n, bool) if legs is None else np.asarray(legs, bool),
        walking=np.zeros(n, bool) if walking is None else np.asarray(walking, bool),
        walk_commands=pd.DataFrame(columns=list(WALK_COMMAND_COLUMNS)),
        steps=pd.DataFrame(steps if steps is not None else [], columns=list(STEP_COLUMNS)))


def _targets(robot, n: int, **joints) -> np.ndarray:
    """(n, n_joints): the initial posture, with the named joints set (scalars or (n,) arrays)."""
    out = np.tile(robot.initial_joint_angles(), (n, 1))
    for name, value in joints.items():
        out[:, robot.joint_index[name]] = value
    return np.clip(out, robot.lower_rad, robot.upper_rad)


def _times(n: int) -> np.ndarray:
    return np.arange(n) / FPS


def _sole_poses(robot, q_rows: np.ndarray, side: str):
    positions, rotations = [], []
    for q in q_rows:
        robot.update(q)
        rotation, position = robot.frame_pose(robot.sole_frames[side])
        positions.append(position)
        rotations.append(rotation)
    return np.array(positions), np.array(rotations)


def _runs(values) -> list:
    """Run-length order of the distinct consecutive values."""
    out = []
    for value in values:
        if not out or out[-1] != value:
            out.append(value)
    return out


def _rotation_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle (rad) between rotation matrices, batched."""
    cos = (np.einsum("nij,nij->n", a, b) - 1.0) / 2.0
    return np.arccos(np.clip(cos, -1.0, 1.0))


# --------------------------------------------------------------------------- tracking


def test_a_statically_reachable_target_is_tracked(nao):
    n = int(3 * FPS)
    goal = {"LShoulderPitch": 0.5, "RShoulderPitch": 1.1, "LShoulderRoll": 0.4,
            "RElbowRoll": 0.8, "LElbowYaw": -0.5, "HeadYaw": 0.4, "HeadPitch": -0.2}
    targets = _targets(nao, n, **goal)
    result = simulate(nao, _mapping(nao, targets), _plan(n), CFG, frame_times=_times(n))
    settled = result.time_s >= 2.0
    error = np.abs(result.robot_rad[settled] - targets[settled])
    assert error.max() < 1e-3
    assert set(result.mode) == {"double"} and set(result.support) == {"both"}
    assert result.com_outside_support_steps == 0 and (result.com_margin_m > 0).all()


def test_moving_arm_targets_are_followed_closely(nao):
    n = int(4 * FPS)
    t = _times(n)
    targets = _targets(nao, n, LShoulderPitch=1.0 + 0.6 * np.sin(2 * t),
                       RShoulderRoll=-0.4 - 0.3 * np.sin(3 * t))
    result = simulate(nao, _mapping(nao, targets), _plan(n), CFG, frame_times=t)
    settled = t >= 1.0
    # The feed-forward target rate makes the lag vanish up to the change of that rate within
    # one frame interval (1.2 rad/s^2 * (1/30 s)^2 ~ 1e-3 rad).
    assert np.abs(result.robot_rad[settled] - targets[settled]).max() < 5e-3


def test_leg_targets_hold_where_leg_imitation_is_off(nao):
    n = int(3 * FPS)
    t = _times(n)
    squat = np.clip(t / 0.5, 0, 1)
    targets = _targets(nao, n, LHipPitch=-0.3 * squat, LKneePitch=0.6 * squat,
                       LAnklePitch=-0.3 * squat, RHipPitch=-0.3 * squat,
                       RKneePitch=0.6 * squat, RAnklePitch=-0.3 * squat)
    legs_on = t >= 1.0
    result = simulate(nao, _mapping(nao, targets), _plan(n, legs=legs_on), CFG, frame_times=t)
    knee = nao.joint_index["LKneePitch"]
    initial = nao.initial_joint_angles()
    # Off: the knees keep their previous (initial) angles although the targets bend them.
    assert np.abs(result.robot_rad[~legs_on, knee] - initial[knee]).max() < 1e-9
    # On: the squat (symmetric, both soles fixed, statically balanced) is reached.
    settled = t >= 2.5
    assert np.abs(result.robot_rad[settled] - targets[settled]).max() < 1e-3


# --------------------------------------------------------------------------- balance


def test_an_unreachable_leaning_pose_ends_stable_and_as_close_as_allowed(nao):
    # Standing on the left foot, the targets throw the torso, an arm and the free leg out to the
    # right: posed as such on the left sole, the COM would leave the left foot.
    n = int(5 * FPS)
    t = _times(n)
    goal = {"LHipRoll": -0.25, "LAnkleRoll": 0.25, "RHipRoll": -0.6, "RShoulderRoll": -1.3,
            "RKneePitch": 0.3, "RHipPitch": -0.2}
    targets = _targets(nao, n, **goal)
    support = np.where(t >= 0.2, "left", "both")

    # Precondition, by forward kinematics alone: the target posture on a flat left sole.
    q = nao.configuration(targets[-1])
    nao.update(q)
    rotation, position = nao.frame_pose(nao.sole_frames["left"])
    q = nao.configuration(targets[-1], rotation.T @ -position, rotation.T)
    nao.update(q)
    assert float(support_polygon(nao, ("left",), "fsr").signed_distance(nao.com()[:2])) < 0

    result = simulate(nao, _mapping(nao, targets), _plan(n, support=support, legs=t >= 0.2),
                      CFG, frame_times=t)
    assert result.mode[-1] == "single" and result.support[-1] == "left"
    assert result.com_outside_support_steps == 0
    margin = CFG.safety_margin_m
    assert result.com_margin_m.min() > margin - 1e-3
    # The COM constraint is what stops it: the COM rests on the safety line.
    assert result.com_margin_m[-1] == pytest.approx(margin, abs=1e-3)
    # As close as the constraints allow: at the final state the QP's optimum is to stay put
    # (Clarabel, independent of the closed forms), so no feasible motion brings the joints
    # nearer their targets.
    q_final = result.q[-1]
    nao.update(q_final)
    rotation, position = nao.frame_pose(nao.sole_frames["left"])
    from imitate_eval.simulate import _flat
    polygon = support_polygon(nao, ("left",), "fsr", poses={"left": _flat((rotation, position))})
    velocity = CFG.feedback_gain_per_s * (targets[-1] - q_final[7:])
    qp = build_qp(KinematicsEvaluator(nao).at(q_final),
                  imitation_tasks(velocity, CFG.base_weight),
                  support_constraints(("left",), polygon, JointLimits.of(nao, CFG.dt_s),
                                      CFG.safety_margin_m))
    reference = solve_qp(qp, frame=n - 1, time_s=float(t[-1]), method="clarabel")
    assert np.abs(reference.v[6:]).max() < 1e-2
    own = solve_qp(qp, frame=n - 1, time_s=float(t[-1]))
    assert own.v == pytest.approx(reference.v, abs=1e-4)
    # ... while the unconstrained wish is far from zero.
    assert np.abs(velocity).max() > 0.5


# --------------------------------------------------------------------------- contacts


def test_soles_stay_fixed_in_double_support_while_the_legs_move(nao):
    n = int(4 * FPS)
    t = _times(n)
    squat = 0.5 - 0.5 * np.cos(np.pi * t / 2.0)
    targets = _targets(nao, n, LHipPitch=-0.4 * squat, LKneePitch=0.8 * squat,
                       LAnklePitch=-0.4 * squat, RHipPitch=-0.4 * squat,
                       RKneePitch=0.8 * squat, RAnklePitch=-0.4 * squat,
                       LHipRoll=0.1 * np.sin(3 * t), LShoulderPitch=1.0 + 0.5 * np.sin(2 * t))
    result = simulate(nao, _mapping(nao, targets), _plan(n, legs=np.ones(n)), CFG,
                      frame_times=t)
    assert np.ptp(result.robot_rad[:, nao.joint_index["LKneePitch"]]) > 0.5  # they did move
    for side in SIDES:
        positions, rotations = _sole_poses(nao, result.q, side)
        assert np.abs(positions - positions[0]).max() < 1e-6
        assert np.abs(positions[:, 2]).max() < 1e-6                 # on the ground
        assert _rotation_distance(rotations, rotations[:1].repeat(n, 0)).max() < 1e-6


def test_the_support_sole_stays_fixed_in_single_support(nao):
    n = int(4 * FPS)
    t = _times(n)
    lift = np.clip((t - 1.5) / 0.5, 0, 1)
    targets = _targets(nao, n, RHipPitch=-0.5 * lift, RKneePitch=1.0 * lift,
                       RAnklePitch=-0.5 * lift, LShoulderPitch=1.0 + 0.5 * np.sin(2 * t))
    support = np.where(t >= 0.3, "left", "both")
    result = simulate(nao, _mapping(nao, targets), _plan(n, support=support, legs=t >= 0.3),
                      CFG, frame_times=t)
    single = result.mode == "single"
    assert single.sum() > 60
    positions, rotations = _sole_poses(nao, result.q[single], "left")
    assert np.abs(positions - positions[0]).max() < 1e-6
    assert _rotation_distance(rotations, rotations[:1].repeat(len(rotations), 0)).max() < 1e-6
    right_z, _ = _sole_poses(nao, result.q[single][-5:], "right")
    assert right_z[:, 2].min() > 0.02                               # the free foot is up


# --------------------------------------------------------------------------- transitions


def test_shift_lift_land_sequence(nao):
    n = int(8 * FPS)
    t = _times(n)
    single = (t >= 1.0) & (t < 4.5)
    lift = np.clip((t - 2.0) / 0.5, 0, 1) * np.clip((4.0 - t) / 0.5, 0, 1)
    targets = _targets(nao, n, RHipPitch=-0.5 * lift, RKneePitch=1.0 * lift,
                       RAnklePitch=-0.5 * lift, RHipRoll=-0.1 * lift)
    support = np.where(single, "left", "both")
    result = simulate(nao, _mapping(nao, targets), _plan(n, support=support, legs=single),
                      CFG, frame_times=t)
    assert _runs(result.mode) == ["double", "switch", "single", "switch", "double"]
    assert result.com_outside_support_steps == 0
    left_p, _ = _sole_poses(nao, result.q, "left")
    right_p, right_r = _sole_poses(nao, result.q, "right")
    # Double -> single: both soles stay on the ground while the COM moves over the left foot.
    shifting = np.flatnonzero(result.mode == "switch")
    first_shift = shifting[shifting < np.flatnonzero(result.mode == "single")[0]]
    assert np.abs(right_p[first_shift, 2]).max() < 1e-6
    assert np.abs(left_p[first_shift, 2]).max() < 1e-6
    first_single = np.flatnonzero(result.mode == "single")[0]
    nao.update(result.q[first_single])
    left_foot = support_polygon(nao, ("left",), "fsr")
    assert float(left_foot.signed_distance(result.com_m[first_single, :2])) >= \
        CFG.safety_margin_m
    assert result.support[first_single] == "left"
    # Single: the right foot goes up with the lifted leg.
    assert right_p[result.mode == "single", 2].max() > 0.03
    # Single -> double: the right sole lands flat on the ground, and stays there.
    landed = np.flatnonzero(result.mode == "double")
    landed = landed[landed > first_single]
    assert np.abs(right_p[landed, 2]).max() < 1e-6
    level = np.array([r[2, 2] for r in right_r[landed]])                # z axis up
    assert (1 - level).max() < 1e-9
    assert set(result.support[landed]) == {"both"}
    assert np.abs(left_p - left_p[0]).max() < 1e-6                      # never moved


def test_an_aborted_shift_returns_to_double_support(nao):
    n = int(2 * FPS)
    t = _times(n)
    support = np.where((t >= 0.5) & (t < 0.6), "right", "both")   # too short to finish
    result = simulate(nao, _mapping(nao, _targets(nao, n)), _plan(n, support=support), CFG,
                      frame_times=t)
    assert _runs(result.mode) == ["double", "switch", "double"]
    assert "single" not in set(result.mode)


# --------------------------------------------------------------------------- walking


def test_walking_moves_the_base_by_the_planned_steps_and_holds_the_arms(nao):
    n = int(3 * FPS)
    t = _times(n)
    steps = [(0, 0.5, 0.9, 0.04, 0.0, 0.0), (0, 0.9, 1.3, 0.04, 0.0, 0.0),
             (0, 1.3, 1.7, 0.0, 0.0, 0.3), (0, 1.7, 2.1, 0.03, 0.0, 0.0)]
    walking = (t >= 0.5) & (t < 2.1)
    arm = nao.joint_index["LShoulderPitch"]
    targets = _targets(nao, n, LShoulderPitch=1.2 + 0.3 * np.sin(4 * t))
    result = simulate(nao, _mapping(nao, targets), _plan(n, walking=walking, steps=steps), CFG,
                      frame_times=t)
    assert _runs(result.mode) == ["double", "walking", "double"]
    # By hand: 8 cm forward, a 0.3 rad turn, then 3 cm along the new heading.
    end = t >= 2.2
    expected_x = 0.08 + 0.03 * np.cos(0.3)
    expected_y = 0.03 * np.sin(0.3)
    assert result.base_x_m[end] == pytest.approx(expected_x, abs=1e-3)
    assert result.base_y_m[end] == pytest.approx(expected_y, abs=1e-3)
    assert result.base_yaw_rad[end] == pytest.approx(0.3, abs=1e-3)
    # Halfway through the first step, half of it (the steps move at a constant rate).
    halfway = np.argmin(np.abs(t - 0.7))
    assert result.base_x_m[halfway] == pytest.approx(0.02, abs=2e-3)
    # The arm holds the posture of the moment before the walk.
    during = result.mode == "walking"
    assert np.ptp(result.robot_rad[during, arm]) < 1e-6
    assert np.ptp(targets[during, arm]) > 0.3
    # The soles moved with the robot and are on the ground at the end.
    for side in SIDES:
        positions, _ = _sole_poses(nao, result.q[end], side)
        assert np.abs(positions[:, 2]).max() < 1e-6


def test_a_walk_asked_on_one_foot_lands_first_then_takes_every_step(nao):
    n = int(5 * FPS)
    t = _times(n)
    support = np.where((t >= 0.3) & (t < 1.2), "left", "both")
    walking = (t >= 1.2) & (t < 2.0)
    steps = [(0, 1.2, 1.6, 0.03, 0.01, 0.0), (0, 1.6, 2.0, 0.03, 0.01, 0.0)]
    result = simulate(nao, _mapping(nao, _targets(nao, n)),
                      _plan(n, support=support, walking=walking, steps=steps), CFG,
                      frame_times=t)
    runs = _runs(result.mode)
    # (a double-support frame between landing and walking is possible, not required)
    assert [m for m in runs if m != "double"] == ["switch", "single", "switch", "walking"]
    assert runs[0] == runs[-1] == "double"
    # The landing delays the walk, which still covers both planned steps.
    first_walk = t[result.mode == "walking"][0]
    assert first_walk > 1.2
    before = np.flatnonzero(result.mode == "walking")[0] - 1
    # The torso still leans where the landing left it; the walk adds the planned 6 cm, 2 cm.
    assert result.base_x_m[-1] - result.base_x_m[before] == pytest.approx(0.06, abs=1e-3)
    assert result.base_y_m[-1] - result.base_y_m[before] == pytest.approx(0.02, abs=1e-3)


# --------------------------------------------------------------------------- bookkeeping


def test_result_shapes_and_values_on_uneven_frame_times(nao):
    rng = np.random.default_rng(5)
    n = 50
    t = np.cumsum(rng.uniform(0.02, 0.05, n))
    targets = _targets(nao, n, HeadYaw=np.linspace(0, 0.5, n))
    result = simulate(nao, _mapping(nao, targets), _plan(n), CFG, frame_times=t)
    assert result.time_s == pytest.approx(t)
    assert result.q.shape == (n, nao.nq) and result.robot_rad.shape == (n, nao.n_joints)
    assert np.array_equal(result.robot_rad, result.q[:, 7:])
    assert result.joint_names == tuple(nao.joint_names)
    assert set(result.mode) <= set(MODES) and set(result.support) <= {"both", "left", "right"}
    assert result.com_m.shape == (n, 3) and result.com_margin_m.shape == (n,)
    assert result.n_steps == int(np.floor((t[-1] - t[0]) / CFG.dt_s + 1e-9)) + 1
    assert 0 <= result.clarabel_steps <= result.n_steps and result.mean_step_us > 0
    # The recorded COM is the robot's COM at the recorded configuration.
    for i in (0, n // 2, n - 1):
        nao.update(result.q[i])
        assert result.com_m[i] == pytest.approx(nao.com(), abs=1e-6)


def test_frame_times_that_do_not_increase_are_rejected(nao):
    n = 5
    t = np.array([0.0, 0.1, 0.1, 0.2, 0.3])
    with pytest.raises(SessionInputError, match="row 2"):
        simulate(nao, _mapping(nao, _targets(nao, n)), _plan(n), CFG, frame_times=t)


def test_an_empty_session_gives_an_empty_result(nao):
    result = simulate(nao, _mapping(nao, _targets(nao, 0)), _plan(0), CFG,
                      frame_times=np.zeros(0))
    assert result.q.shape == (0, nao.nq) and result.n_steps == 0


# --------------------------------------------------------------------------- the fast paths


def _free_flyer_step_extended(q_base, twist):
    """The free flyer moved by the exponential of ``twist`` (6,), in extended precision
    (np.longdouble), from the textbook formulas: Rodrigues' rotation, the left Jacobian V, the
    quaternion product; each coefficient by its series below 1e-3 rad (many terms) and in
    closed form above. A reference for rounding, independent of the kernel's float64 code."""
    ld = np.longdouble
    p0, (x, y, z, w) = q_base[:3].astype(ld), q_base[3:7].astype(ld)
    u, omega = twist[:3].astype(ld), twist[3:].astype(ld)
    t = np.sqrt(omega @ omega)
    if t < 1e-3:
        t2 = t * t
        a = sum((-t2) ** k / ld(math.factorial(2 * k + 2)) for k in range(6))
        b = sum((-t2) ** k / ld(math.factorial(2 * k + 3)) for k in range(6))
        half_sinc = sum((-t2 / 4) ** k / ld(math.factorial(2 * k + 1)) for k in range(6)) / 2
    else:
        half_sinc = np.sin(t / 2) / t
        a, b = 2 * half_sinc * half_sinc, (t - np.sin(t)) / t ** 3   # 1 - cos t = 2 sin^2
    half_cos = np.cos(t / 2)
    skew = np.array([[0, -omega[2], omega[1]], [omega[2], 0, -omega[0]],
                     [-omega[1], omega[0], 0]], dtype=ld)
    V = np.eye(3, dtype=ld) + a * skew + b * (skew @ skew)
    R0 = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                   [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                   [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    sx, sy, sz = half_sinc * omega
    quaternion = np.array([w * sx + x * half_cos + y * sz - z * sy,
                           w * sy - x * sz + y * half_cos + z * sx,
                           w * sz + x * sy - y * sx + z * half_cos,
                           w * half_cos - x * sx - y * sy - z * sz])
    quaternion /= np.sqrt(quaternion @ quaternion)
    if quaternion @ np.array([x, y, z, w]) < 0:
        quaternion = -quaternion
    return np.concatenate([p0 + R0 @ (V @ u), quaternion])


def test_integration_matches_pinocchio_on_the_whole_model(nao):
    # robot.integrate integrates the free flyer alone (the joints add up), by its own
    # exponential map: Pinocchio's integrate of the full model (mimic joints expanded) for the
    # formulas, and an extended-precision evaluation for the rounding. Turns per step from
    # 1e-7 to 6 rad, log-uniform: the series form below 1e-4, the closed form above, beyond pi
    # (the quaternion's sign); the balancer's are 1e-5 to 1e-2.
    import pinocchio

    rng = np.random.default_rng(0)
    for turn in 10.0 ** rng.uniform(-7.0, np.log10(6.0), 300):
        q = nao.configuration(rng.uniform(nao.lower_rad, nao.upper_rad), rng.normal(size=3),
                              pinocchio.rpy.rpyToMatrix(*rng.normal(size=3)))
        v = rng.normal(0.0, 1.0, nao.nv)
        v[3:6] *= turn / np.linalg.norm(v[3:6])    # rad per unit of time
        dt = float(rng.uniform(0.001, 1.0))
        v /= dt
        got = nao.integrate(q, v, dt)
        full = pinocchio.integrate(nao.model, nao.full_configuration(q),
                                   nao.velocity_map @ (v * dt))
        assert got[7:] == pytest.approx(q[7:] + v[6:] * dt, abs=1e-15)
        # Pinocchio's closed form of (1 - cos t) / t^2 loses up to eps / t of the displacement
        # to cancellation (8e-15 seen at 1.7e-2 rad), hence a looser tolerance for it ...
        assert got[:7] == pytest.approx(full[:7], abs=1e-12)
        # ... and a tight one against the extended-precision reference.
        reference = _free_flyer_step_extended(q[:7], v[:6] * dt).astype(float)
        # A few units in the last place of the position's and the displacement's size.
        scale = 1.0 + np.abs(q[:3]).max() + np.linalg.norm(v[:3] * dt)
        assert got[:7] == pytest.approx(reference, abs=1e-15 * scale)


def test_a_partial_update_leaves_the_soles_and_the_com_as_a_full_one(nao):
    rng = np.random.default_rng(1)
    q = nao.configuration(rng.uniform(nao.lower_rad, nao.upper_rad), rng.normal(size=3))
    nao.update(q)
    full = [nao.com(), nao.com_jacobian()] + [x for side in SIDES for x in (
        *nao.frame_pose(nao.sole_frames[side]), nao.frame_jacobian(nao.sole_frames[side]))]
    nao.update(nao.configuration(nao.initial_joint_angles()))
    soles = tuple(nao.sole_frames[side] for side in SIDES)
    nao.update(q, soles, com=False)
    nao.update_com()
    partial = [nao.com(), nao.com_jacobian()] + [x for side in SIDES for x in (
        *nao.frame_pose(nao.sole_frames[side]), nao.frame_jacobian(nao.sole_frames[side]))]
    for a, b in zip(full, partial, strict=True):
        assert np.array_equal(a, b)
    stacked = nao.frame_jacobians(soles)
    assert np.array_equal(stacked, np.vstack([nao.frame_jacobian(f) for f in soles]))
    with_com = nao.frame_jacobians(soles[:1], com=True)
    assert np.array_equal(with_com, np.vstack([nao.frame_jacobian(soles[0]),
                                               nao.com_jacobian()]))
    placements = nao.frame_placements(soles)
    for i, frame in enumerate(soles):
        rotation, position = nao.frame_pose(frame)
        assert np.array_equal(placements[i, :3, :3], rotation)
        assert np.array_equal(placements[i, :3, 3], position)


def _shift_lift_land_walk(nao):
    """Shift, lift, land, then walk: every kind of step (COM task, swing task, single and
    double support, walking), with noisy arm targets."""
    n = int(6 * FPS)
    t = _times(n)
    single = (t >= 0.5) & (t < 3.0)
    lift = np.clip((t - 1.2) / 0.4, 0, 1) * np.clip((2.6 - t) / 0.4, 0, 1)
    rng = np.random.default_rng(3)
    targets = _targets(nao, n, RHipPitch=-0.5 * lift, RKneePitch=1.0 * lift,
                       RAnklePitch=-0.5 * lift,
                       LShoulderPitch=1.2 + 0.4 * np.sin(3 * t) + rng.normal(0, 0.05, n),
                       RShoulderRoll=-0.3 + rng.normal(0, 0.08, n))
    walking = (t >= 4.0) & (t < 5.2)
    steps = [(0, 4.0, 4.4, 0.04, 0.0, 0.0), (0, 4.4, 4.8, 0.0, 0.0, 0.2),
             (0, 4.8, 5.2, 0.03, 0.01, 0.0)]
    plan = _plan(n, support=np.where(single, "left", "both"), legs=single, walking=walking,
                 steps=steps)
    return _mapping(nao, targets), plan, t


def test_warm_starts_and_clarabel_do_not_change_the_simulation(nao, monkeypatch):
    # The same session three ways: as it runs (warm starts); every step solved from zero
    # multipliers; every step solved by Clarabel and polished (no Newton step allowed to the
    # structured solver's own starts). The optimum is unique, so the robot is the same.
    mapping, plan, t = _shift_lift_land_walk(nao)
    fast = simulate(nao, mapping, plan, CFG, frame_times=t)
    structured = fast.steps_by_path["closed_form"] + fast.steps_by_path["clipped"] + \
        fast.steps_by_path["active_set"]
    assert structured >= 0.95 * fast.n_steps
    assert sum(fast.steps_by_path.values()) == fast.n_steps
    assert fast.clarabel_steps == fast.steps_by_path["clarabel"] == 0
    assert set(fast.mode) == set(MODES)

    import imitate_eval.simulate as simulate_module

    solve = simulate_module.solve_qp
    monkeypatch.setattr(simulate_module, "solve_qp",
                        lambda qp, **kw: solve(qp, **{**kw, "previous": None}))
    # The compiled double-support tick's own warm start too.
    cold_ticks = []
    monkeypatch.setattr(simulate_module, "warm_start_of", lambda *args: cold_ticks.append(1))
    cold = simulate(nao, mapping, plan, CFG, frame_times=t)
    assert len(cold_ticks) >= 50      # the double-support ticks, from zero multipliers
    monkeypatch.undo()
    monkeypatch.setattr(balance, "DUAL_MAX_SOLVES", 0)
    monkeypatch.setattr(balance, "RESTART_MAX_SOLVES", 0)
    by_clarabel = simulate(nao, mapping, plan, CFG, frame_times=t)
    assert by_clarabel.steps_by_path["clarabel"] > 0.5 * by_clarabel.n_steps
    for other in (cold, by_clarabel):
        assert list(fast.mode) == list(other.mode)
        assert np.abs(fast.q - other.q).max() < 1e-7
        assert np.abs(fast.com_m - other.com_m).max() < 1e-7


def _same_bits(a, b) -> None:
    """Two NamedTuples field by field: arrays byte for byte, the rest equal (their QP and
    solution fields compared on their own)."""
    for name, x, y in zip(a._fields, a, b, strict=True):
        if isinstance(x, np.ndarray):
            assert x.shape == y.shape and x.tobytes() == y.tobytes(), name
        elif name not in ("qp", "solution", "layout"):
            assert x == y, name


def test_the_compiled_tick_is_the_assembled_one_to_the_last_bit(nao):
    # Along a run through every mode (double support with the legs imitated and held, the
    # shift, single support, the landing, the walk), and from a state without a warm start
    # now and then: at every tick of a mode without a task of its own the compiled tick and
    # the QP assembled part by part (build_qp, solve_qp, the integration) give the same
    # problem, solution and state, bit for bit (the same functions in the same order; nothing
    # may reassociate a sum).
    import dataclasses

    import imitate_eval.simulate as simulate_module

    mapping, plan, t = _shift_lift_land_walk(nao)
    plan = dataclasses.replace(plan, leg_imitation=plan.leg_imitation | (t < 0.3))
    prepared = prepare(nao, mapping, plan, CFG, frame_times=t)
    loop, context = prepared.start, prepared.context
    compared = set()
    for k, tick in enumerate(prepared.ticks):
        loop = simulate_module.transition(loop, tick, context)
        mode = loop.mode
        legs = mode.legs
        if legs == simulate_module.LEGS_IMITATE and not tick.legs_free:
            legs = simulate_module.LEGS_HELD
        # The modes with a task of their own (the shift, the landing) are assembled.
        compiles = isinstance(mode, simulate_module._CompiledBalance)
        assert compiles == (mode.tasks(loop, tick, context) == ())
        for state in ((loop, loop._replace(solution=None)) if k % 7 == 3 else (loop,)
                      ) if compiles else ():
            compiled = simulate_module.compiled_support_tick(mode, state, tick, context, legs)
            assert compiled is not None
            assembled = simulate_module.assembled_balance(mode, state, tick, context, legs)
            _same_bits(compiled.solution.qp, assembled.solution.qp)
            _same_bits(compiled.solution, assembled.solution)
            _same_bits(compiled, assembled)
            assert compiled.solution.qp.layout is assembled.solution.qp.layout
            compared.add((mode.name, legs, state.solution is None))
        loop, _ = simulate_module.step(loop, tick, context)
    assert {name for name, _, _ in compared} == {"double", "single", "walking"}
    assert {legs for _, legs, _ in compared} == {simulate_module.LEGS_IMITATE,
                                                 simulate_module.LEGS_HELD}
    assert {cold for _, _, cold in compared} == {True, False}


@pytest.mark.slow
def test_a_noisy_synthetic_minute_is_balanced_fast_and_without_clarabel(nao):
    from imitate_eval.mapping import map_session
    from imitate_eval.modes import plan_modes
    from imitate_eval.synth import synthesize

    session = synthesize("experiment1", noise=True, seed=1, duration_scale=6.0).session
    mapping = map_session(session, nao, Config())
    plan = plan_modes(session, Config())
    result = simulate(nao, mapping, plan, CFG, frame_times=session.time_s)
    assert result.clarabel_steps <= 0.001 * result.n_steps
    assert result.steps_by_path["cold_restart"] <= 0.01 * result.n_steps
    # Generous: the project's target is 100 us on a quiet core (benchmarks/bench_balance.py);
    # this only catches a path gone astray.
    assert result.mean_step_us < 1000.0


@pytest.mark.parametrize("yaw_rad", [0.0, 0.1, -0.3, 3.0, -3.1, np.pi])
def test_ground_move_is_the_rigid_motion_of_the_base(yaw_rad):
    """The walk's ground motion ``x -> Rz x + t`` applied to the base pose, checked against the
    rotation matrices composed directly (Pinocchio's quaternion convention, x y z w)."""
    import pinocchio

    from imitate_eval.simulate import _ground_move

    rng = np.random.default_rng(3)
    q = np.concatenate([rng.normal(size=3), rng.normal(size=4), rng.normal(size=5)])
    q[3:7] /= np.linalg.norm(q[3:7])
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    rotation_z = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    translation = np.array([0.3, -0.2, 0.0])
    base = pinocchio.Quaternion(q[6], q[3], q[4], q[5]).toRotationMatrix()

    moved = _ground_move(q, rotation_z, translation)

    assert np.allclose(moved[:3], rotation_z @ q[:3] + translation, atol=1e-14)
    assert np.isclose(np.linalg.norm(moved[3:7]), 1.0, atol=1e-14)
    moved_rotation = pinocchio.Quaternion(moved[6], moved[3], moved[4], moved[5])
    assert np.allclose(moved_rotation.toRotationMatrix(), rotation_z @ base, atol=1e-13)
    assert np.array_equal(moved[7:], q[7:])


def _tilted_landing(nao):
    """On the left foot from 1 s to 4 s; the lifted leg holds a tilted foot (ankle pitch off
    the flat-foot value) until the end: ``(mapping, plan, t)``."""
    n = int(8 * FPS)
    t = _times(n)
    single = (t >= 1.0) & (t < 4.0)
    lift = np.clip((t - 2.0) / 0.5, 0, 1)
    targets = _targets(nao, n, RHipPitch=-0.5 * lift, RKneePitch=1.0 * lift,
                       RAnklePitch=-0.2 * lift, RHipRoll=-0.1 * lift)
    return _mapping(nao, targets), _plan(n, support=np.where(single, "left", "both"),
                                         legs=single), t


def test_the_swing_foot_is_levelled_before_it_is_lowered(nao):
    """Paper 4.4: the swing foot is first set parallel to the ground, then lowered."""
    mapping, plan, t = _tilted_landing(nao)
    result = simulate(nao, mapping, plan, CFG, frame_times=t)
    first_single = np.flatnonzero(result.mode == "single")[0]
    landing = np.flatnonzero(result.mode == "switch")
    landing = landing[landing > first_single]
    right_p, right_r = _sole_poses(nao, result.q[landing], "right")
    tilt = np.arccos(np.clip([r[2, 2] for r in right_r], -1.0, 1.0))
    assert tilt[0] > 0.1                      # tilted when the landing starts
    # While it is levelled the foot holds its height as a weighted task (swing_task_weight
    # against the leg's joint targets), which yields a millimetre or two; the lowering proper
    # (at swing_lower_speed_m_s) starts only once the sole is level.
    lowered = right_p[:, 2] < right_p[0, 2] - 5e-3
    assert lowered.any()
    assert tilt[lowered].max() <= CFG.landing_tilt_tolerance_rad + 1e-6


# --------------------------------------------------------------------------- typed settings


def test_simulate_takes_the_balance_section_only(nao):
    n = 3
    with pytest.raises(TypeError, match="config.balance"):
        simulate(nao, _mapping(nao, _targets(nao, n)), _plan(n), Config(), frame_times=_times(n))


# --------------------------------------------------------------------------- the state machine


def test_the_transitions_are_a_pure_function_of_the_state_and_the_tick(nao):
    # The start state, asked for the left foot: the COM shift towards the left foot's centre,
    # and the state given is left as it was; asked to walk: walking, the arms' posture held.
    from imitate_eval.simulate import ShiftingCom, Walking, transition

    n = 10
    prepared = prepare(nao, _mapping(nao, _targets(nao, n)), _plan(n), CFG,
                       frame_times=_times(n))
    start, context = prepared.start, prepared.context
    tick = prepared.ticks[0]
    assert transition(start, tick, context) is start            # nothing asked: no change
    shifted = transition(start, tick._replace(stand_on="left"), context)
    assert isinstance(shifted.mode, ShiftingCom) and shifted.mode.side == "left"
    anchor = start.contacts.anchor("left")
    corners = support_polygon(nao, ("left",), "fsr", poses={"left": anchor}).vertices_m
    assert shifted.mode.goal_xy_m == pytest.approx(corners.mean(axis=0), abs=1e-12)
    assert shifted.mode.name == "switch" and start.mode.name == "double"
    assert shifted.contacts is start.contacts                   # both feet still held
    walking = transition(start, tick._replace(walk=True), context)
    assert isinstance(walking.mode, Walking)
    assert np.array_equal(walking.arm_hold, start.q[7:]) and walking.arm_hold is not start.q
    # Back from the shift when the request goes: double support again.
    assert transition(shifted, tick, context).mode.name == "double"


def test_a_swing_foot_still_tilted_after_the_timeout_is_lowered_and_flagged(nao):
    # The levelling state, LANDING_ORIENT_TIMEOUT_S after it began, with the swing sole tilted
    # 0.2 rad: lowered anyway, a forced landing. Level, or before the timeout: not forced.
    from imitate_eval.simulate import (
        LANDING_ORIENT_TIMEOUT_S,
        LevellingSwingFoot,
        LoweringSwingFoot,
        transition,
    )

    n = 10
    prepared = prepare(nao, _mapping(nao, _targets(nao, n)), _plan(n), CFG,
                       frame_times=_times(n))
    start, context = prepared.start, prepared.context
    tilted_q = start.q.copy()
    tilted_q[7 + nao.joint_index["RAnklePitch"]] = 0.2
    tilted = start._replace(kinematics=context.evaluator.at(tilted_q))
    tick = prepared.ticks[0]._replace(stand_on=None, time_s=5.0)
    late = tilted._replace(mode=LevellingSwingFoot("left", 5.0 - LANDING_ORIENT_TIMEOUT_S))
    lowered = transition(late, tick, context)
    assert lowered.mode == LoweringSwingFoot("left", forced=True)
    assert lowered.fallbacks & Fallback.FORCED_LANDING
    early = tilted._replace(mode=LevellingSwingFoot("left", 5.0 - 0.5))
    assert transition(early, tick, context) is early
    level = start._replace(mode=LevellingSwingFoot("left", 5.0 - 0.5))
    assert transition(level, tick, context).mode == LoweringSwingFoot("left", forced=False)
    assert transition(late, tick._replace(stand_on="left"), context).mode.name == "single"


# --------------------------------------------------------------------------- fallbacks


def test_a_session_without_fallbacks_counts_none_and_flags_no_frame(nao):
    mapping, plan, t = _shift_lift_land_walk(nao)
    result = simulate(nao, mapping, plan, CFG, frame_times=t)
    counts = result.fallbacks.to_dict()
    assert counts == {"projection_failures": 0, "projection_unconverged": 0,
                      "limits_released": 0, "joint_limit_violations": 0, "forced_landings": 0,
                      "clarabel_not_solved": {}}
    columns = result.fallback_columns()
    assert set(columns) == set(FALLBACK_COLUMNS)
    assert all(values.shape == (len(t),) and not values.any() for values in columns.values())


def test_a_forced_landing_is_counted_flagged_and_still_lands_flat(nao):
    # A levelling tolerance of 1e-5 rad is not reached within LANDING_ORIENT_TIMEOUT_S (the
    # sole's tilt decays at the feedback gain's rate): the sole is lowered anyway, once, and
    # lands level.
    import dataclasses

    from imitate_eval.simulate import LANDING_ORIENT_TIMEOUT_S

    mapping, plan, t = _tilted_landing(nao)
    strict = dataclasses.replace(CFG, landing_tilt_tolerance_rad=1e-5)
    result = simulate(nao, mapping, plan, strict, frame_times=t)
    assert result.fallbacks.forced_landings == 1
    flagged = np.flatnonzero(result.fallback_columns()["fallback_forced_landing"])
    assert len(flagged) == 1
    landing_start = t[np.flatnonzero((result.mode == "switch") & (t > 3.0))[0]]
    assert t[flagged[0]] == pytest.approx(landing_start + LANDING_ORIENT_TIMEOUT_S, abs=0.05)
    assert result.mode[-1] == "double"
    _, rotations = _sole_poses(nao, result.q[-5:], "right")
    assert (1 - rotations[:, 2, 2]).max() < 1e-9                 # snapped level
    # With the default tolerance the same landing is not forced.
    default = simulate(nao, mapping, plan, CFG, frame_times=t)
    assert default.fallbacks.forced_landings == 0


def test_a_failed_projection_is_counted_and_flags_its_frame(nao, monkeypatch):
    # The fifth correction of the run cannot be solved (as with a NaN, or contradictory sole
    # equations): the configuration before it is kept, and the failure is counted once and
    # flags one frame.
    mapping, plan, t = _shift_lift_land_walk(nao)
    projection_step = contacts_module.projection_step
    calls = []

    def failing_once(*args):
        code, largest = projection_step(*args)
        if code < contacts_module.STEP_CORRECTED:   # no correction in this iteration
            return code, largest
        calls.append(1)
        return (contacts_module.STEP_FAILED if len(calls) == 5 else code), largest

    monkeypatch.setattr(contacts_module, "projection_step", failing_once)
    result = simulate(nao, mapping, plan, CFG, frame_times=t)
    assert len(calls) > 5
    assert result.fallbacks.projection_failures == 1
    assert result.fallback_columns()["fallback_projection"].sum() == 1
    assert result.fallbacks.projection_unconverged == 0


def test_clarabel_almost_solved_is_certified_counted_or_rejected(nao, monkeypatch):
    # Every step sent to Clarabel (no Newton step allowed to the structured starts), which
    # answers "AlmostSolved": accepted with its KKT certificate, counted by status and flagged
    # on every frame; the same answer pushed off the optimum is rejected with a SolverError
    # that names the frame.
    n = int(0.5 * FPS)
    t = _times(n)
    targets = _targets(nao, n, LShoulderPitch=1.0 + 0.3 * np.sin(4 * t))
    monkeypatch.setattr(balance, "DUAL_MAX_SOLVES", 0)
    monkeypatch.setattr(balance, "RESTART_MAX_SOLVES", 0)
    monkeypatch.setattr(balance, "POLISH_MAX_SOLVES", 0)
    run_clarabel = balance._run_clarabel

    class Relabelled:
        def __init__(self, solution, shift=0.0):
            self.status = "SolverStatus.AlmostSolved"
            self.x = list(np.asarray(solution.x) + shift)
            self.z, self.s = solution.z, solution.s

    monkeypatch.setattr(balance, "_run_clarabel", lambda *a: Relabelled(run_clarabel(*a)))
    result = simulate(nao, _mapping(nao, targets), _plan(n), CFG, frame_times=t)
    assert result.steps_by_path["clarabel"] == result.n_steps
    assert result.fallbacks.clarabel_not_solved == {"AlmostSolved": result.n_steps}
    assert result.fallback_columns()["fallback_clarabel"].all()
    monkeypatch.setattr(balance, "_run_clarabel",
                        lambda *a: Relabelled(run_clarabel(*a), shift=1e-3))
    with pytest.raises(SolverError, match="not certified") as info:
        simulate(nao, _mapping(nao, targets), _plan(n), CFG, frame_times=t)
    assert info.value.frame == 0 and info.value.status == "AlmostSolved"
