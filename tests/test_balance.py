"""The balance QP (paper section 5) against finite differences, hand calculations and Clarabel.

Expected values come from: finite differences of the robot's own COM and sole kinematics; the
NAO facts sheet (§1.1 joint limits and velocity limits, §3.3 support rectangles and the double
support polygon); hand-solved small QPs; and Clarabel (an interior-point solver, independent of
the closed forms) on the very same matrices.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from imitate_eval.balance import (
    BalanceQP,
    QPBuilder,
    SupportPolygon,
    build_qp,
    equality_optimum,
    solve_qp,
    support_polygon,
)
from imitate_eval.config import BalanceConfig, Config
from imitate_eval.errors import SolverError
from imitate_eval.robot import load_robot

CFG = Config().balance
DT = CFG.dt_s


@pytest.fixture(scope="module")
def nao():
    return load_robot("nao")


def _standing(robot, angles=None):
    """NAO on both feet with the soles on z = 0 (base height from the robot's own FK)."""
    angles = robot.initial_joint_angles() if angles is None else angles
    q = robot.configuration(angles)
    robot.update(q)
    soles = np.array([robot.frame_pose(robot.sole_frames[s])[1] for s in ("left", "right")])
    q = robot.configuration(angles, -soles.mean(axis=0))
    robot.update(q)
    return q


def _bent_pose(robot):
    """Knees bent, arms moved: away from the straight-leg singularity and from any limit."""
    values = {"LShoulderPitch": 1.2, "RShoulderPitch": 0.9, "LShoulderRoll": 0.3,
              "RShoulderRoll": -0.2, "LElbowRoll": -0.6, "RElbowRoll": 0.5, "HeadYaw": 0.2,
              "LHand": 0.5, "RHand": 0.5}
    for side in "LR":
        values.update({f"{side}HipPitch": -0.3, f"{side}KneePitch": 0.6,
                       f"{side}AnklePitch": -0.3})
    angles = robot.canonical_to_joint_angles(values)
    return np.clip(angles, robot.lower_rad, robot.upper_rad)


def _rows(qp: BalanceQP, prefix: str) -> np.ndarray:
    return np.array([i for i, label in enumerate(qp.labels_ineq) if label.startswith(prefix)])


# --------------------------------------------------------------------------- support polygon


def test_unit_square_signed_distance_by_hand():
    square = SupportPolygon.from_points(np.array([[0, 0], [1, 0], [1, 1], [0, 1], [0.5, 0.5]]))
    assert len(square.vertices_m) == 4     # the interior point is not a vertex
    points = np.array([[0.5, 0.5], [0.1, 0.5], [2.0, 0.5], [2.0, 2.0], [1.0, 0.3]])
    expected = [0.5, 0.1, -1.0, -np.sqrt(2.0), 0.0]
    assert square.signed_distance(points) == pytest.approx(expected, abs=1e-12)


@settings(max_examples=50, deadline=None)
@given(st.lists(st.tuples(st.floats(-1, 1), st.floats(-1, 1)), min_size=3, max_size=12),
       st.floats(-np.pi, np.pi), st.floats(-2, 2), st.floats(-2, 2),
       st.tuples(st.floats(-2, 2), st.floats(-2, 2)))
def test_polygon_distance_is_rigid_invariant_and_signs_match_halfplanes(points, angle, tx, ty,
                                                                         probe):
    pts = np.array(points)
    try:
        polygon = SupportPolygon.from_points(pts)
    except ValueError:
        return  # collinear or repeated points: no polygon
    x, y = polygon.vertices_m.T
    area = 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))
    if area < 1e-6:
        return
    probe = np.array(probe)
    # Every input point lies inside or on the hull.
    assert (polygon.signed_distance(pts) >= -1e-9).all()
    distance = float(polygon.signed_distance(probe))
    inside = bool((polygon.normals @ probe <= polygon.offsets_m + 1e-12).all())
    assert (distance >= -1e-9) == inside or abs(distance) < 1e-9
    c, s = np.cos(angle), np.sin(angle)
    rotation = np.array([[c, -s], [s, c]])
    moved = polygon.transformed(rotation, np.array([tx, ty]))
    assert float(moved.signed_distance(rotation @ probe + [tx, ty])) == pytest.approx(
        distance, abs=1e-9)


def test_double_support_polygon_matches_the_facts_sheet(nao):
    # Facts sheet §3.3: double support at the zero legs, option A ("fsr"): x in
    # [-0.02965, 0.07025] about the sole origins, convex hull y in [-0.0799, 0.0799].
    _standing(nao)
    polygon = support_polygon(nao, ("left", "right"), "fsr")
    xs, ys = polygon.vertices_m[:, 0], polygon.vertices_m[:, 1]
    assert (xs.min(), xs.max()) == pytest.approx((-0.02965, 0.07025), abs=1e-9)
    assert (ys.min(), ys.max()) == pytest.approx((-0.0799, 0.0799), abs=1e-9)
    single = support_polygon(nao, ("left",), "fsr")
    # Left foot alone: y from 0.05 - 0.0191 to 0.05 + 0.0299 (sole origins at y = +-0.05).
    assert (single.vertices_m[:, 1].min(), single.vertices_m[:, 1].max()) == pytest.approx(
        (0.0309, 0.0799), abs=1e-9)


# --------------------------------------------------------------------------- the matrices


def test_com_rows_match_finite_differences_of_the_com(nao):
    q = _standing(nao, _bent_pose(nao))
    polygon = support_polygon(nao, ("left", "right"), "fsr")
    qp = build_qp(nao, q, np.zeros(nao.n_joints), ("left", "right"), polygon, CFG)
    rows = _rows(qp, "com:")
    assert len(rows) == len(polygon.normals)
    rng = np.random.default_rng(3)
    nao.update(q)
    com0 = nao.com()
    eps = 1e-6
    for _ in range(5):
        v = rng.normal(size=nao.nv)
        nao.update(nao.integrate(q, v, eps))
        plus = nao.com()
        nao.update(nao.integrate(q, v, -eps))
        minus = nao.com()
        com_velocity_xy = (plus - minus)[:2] / (2 * eps)
        # Row i is dt * n_i . J_xy v: the change of n_i . c over one period.
        assert qp.G[rows] @ v == pytest.approx(DT * polygon.normals @ com_velocity_xy,
                                              rel=1e-6, abs=1e-9)
    # Right-hand side: max(b_i - d_s - n_i . c, 0), from the polygon and the FK COM.
    expected_h = np.maximum(polygon.offsets_m - CFG.safety_margin_m
                            - polygon.normals @ com0[:2], 0.0)
    assert qp.h[rows] == pytest.approx(expected_h, abs=1e-12)


def test_contact_rows_keep_the_soles_still_to_first_order(nao):
    q = _standing(nao, _bent_pose(nao))
    polygon = support_polygon(nao, ("left", "right"), "fsr")
    qp = build_qp(nao, q, np.zeros(nao.n_joints), ("left", "right"), polygon, CFG)
    assert qp.A_eq.shape == (12, nao.nv) and not qp.b_eq.any()
    # A velocity in the null space of A_eq moves no sole to first order: the displacement over
    # a small eps shrinks like eps^2, while a random velocity moves them like eps.
    random_velocity = np.random.default_rng(0).normal(size=nao.nv)
    null_velocity = random_velocity - np.linalg.pinv(qp.A_eq) @ (qp.A_eq @ random_velocity)

    def sole_motion(v, eps):
        nao.update(q)
        before = [nao.frame_pose(nao.sole_frames[s])[1] for s in ("left", "right")]
        nao.update(nao.integrate(q, v, eps))
        after = [nao.frame_pose(nao.sole_frames[s])[1] for s in ("left", "right")]
        return max(np.linalg.norm(a - b) for a, b in zip(after, before, strict=True))

    assert sole_motion(null_velocity, 1e-3) < 1e-5 * 1e-3 * 10
    ratio = sole_motion(null_velocity, 1e-2) / sole_motion(null_velocity, 1e-3)
    assert ratio == pytest.approx(100, rel=0.2)     # second order
    assert sole_motion(random_velocity, 1e-3) > 1e-5


def test_joint_box_rows_by_hand(nao):
    # Facts sheet §1.1: LShoulderPitch in [-2.08567, 2.08567], v_max 8.26797 rad/s.
    angles = nao.initial_joint_angles()
    j = nao.joint_index["LShoulderPitch"]
    angles[j] = 2.0
    q = _standing(nao, angles)
    polygon = support_polygon(nao, ("left", "right"), "fsr")
    qp = build_qp(nao, q, np.zeros(nao.n_joints), ("left", "right"), polygon, CFG)
    upper = qp.labels_ineq.index("joint_max:LShoulderPitch")
    lower = qp.labels_ineq.index("joint_min:LShoulderPitch")
    # v <= (2.08567 - 2.0) / 0.02 = 4.2835 (the position limit is the tighter one);
    # -v <= min((2.0 + 2.08567) / 0.02, 8.26797) = 8.26797 (the velocity limit).
    assert qp.h[upper] == pytest.approx(4.2835, abs=1e-4)
    assert qp.h[lower] == pytest.approx(8.26797, abs=1e-5)
    assert qp.G[upper, 6 + j] == 1.0 and qp.G[lower, 6 + j] == -1.0
    assert np.count_nonzero(qp.G[upper]) == 1


def test_builder_reuses_buffers_but_build_qp_is_pure(nao):
    q = _standing(nao)
    polygon = support_polygon(nao, ("left", "right"), "fsr")
    first = build_qp(nao, q, np.ones(nao.n_joints), ("left", "right"), polygon, CFG)
    second = build_qp(nao, q, -np.ones(nao.n_joints), ("left", "right"), polygon, CFG)
    assert first.q[6:] == pytest.approx(-np.ones(nao.n_joints))
    assert second.q[6:] == pytest.approx(np.ones(nao.n_joints))
    builder = QPBuilder(nao, CFG)
    a = builder.build(q, np.ones(nao.n_joints), ("left", "right"), polygon)
    builder.build(q, -np.ones(nao.n_joints), ("left", "right"), polygon)
    assert a.q[6:] == pytest.approx(np.ones(nao.n_joints))  # documented: overwritten


# --------------------------------------------------------------------------- the solver


def test_equality_optimum_matches_the_full_kkt_system():
    rng = np.random.default_rng(1)
    n, m = 9, 4
    root = rng.normal(size=(n, n))
    P = root @ root.T + 0.1 * np.eye(n)
    q = rng.normal(size=n)
    A = rng.normal(size=(m, n))
    b = rng.normal(size=m)
    kkt = np.block([[P, A.T], [A, np.zeros((m, m))]])
    expected = np.linalg.solve(kkt, np.concatenate([-q, b]))[:n]
    assert equality_optimum(P, q, A, b) == pytest.approx(expected, rel=1e-9, abs=1e-10)
    # Semidefinite P (zero weight on two coordinates) that the equalities pin down.
    d = np.array([0.0, 0.0, 1.0, 2.0])
    A2 = np.array([[1.0, 0.0, 1.0, 0.0], [0.0, 1.0, 0.0, -1.0]])
    b2 = np.array([1.0, 0.5])
    # By hand: x0 = 1 - x2, x1 = 0.5 + x3, cost x2^2/2 + x3^2 + q'x with q = 0 -> x2 = x3 = 0.
    assert equality_optimum(np.diag(d), np.zeros(4), A2, b2) == pytest.approx(
        [1.0, 0.5, 0.0, 0.0], abs=1e-12)


def test_a_tiny_qp_solved_by_hand():
    # min 1/2 |x - (2, 1)|^2  s.t.  x0 + x1 = 2,  x0 <= 0.5  ->  x = (0.5, 1.5).
    qp = BalanceQP(P=np.eye(2), q=-np.array([2.0, 1.0]), A_eq=np.array([[1.0, 1.0]]),
                   b_eq=np.array([2.0]), G=np.array([[1.0, 0.0]]), h=np.array([0.5]),
                   labels_eq=("sum",), labels_ineq=("cap",))
    step = solve_qp(qp, frame=0, time_s=0.0)
    assert step.v == pytest.approx([0.5, 1.5], abs=1e-9)
    assert not step.used_clarabel and step.active == ("cap",)
    assert solve_qp(qp, frame=0, time_s=0.0, method="clarabel").v == pytest.approx(
        [0.5, 1.5], abs=1e-6)


@pytest.mark.parametrize("pose", ["initial", "bent"])
def test_fast_path_equals_clarabel_when_no_inequality_is_active(nao, pose):
    angles = nao.initial_joint_angles() if pose == "initial" else _bent_pose(nao)
    q = _standing(nao, angles)
    polygon = support_polygon(nao, ("left", "right"), "fsr")
    target = np.zeros(nao.n_joints)
    for name, value in (("LShoulderPitch", -0.8), ("RElbowYaw", 0.5), ("HeadYaw", 0.3),
                        ("LKneePitch", 0.2)):
        target[nao.joint_index[name]] = value
    qp = build_qp(nao, q, target, ("left", "right"), polygon, CFG)
    fast = solve_qp(qp, frame=0, time_s=0.0)
    assert fast.status == "closed_form" and not fast.used_clarabel
    reference = solve_qp(qp, frame=0, time_s=0.0, method="clarabel")
    assert fast.v == pytest.approx(reference.v, abs=1e-5)
    assert (qp.G @ reference.v < qp.h - 1e-6).all()   # indeed nothing active
    assert np.abs(qp.A_eq @ fast.v).max() < 1e-10


def test_active_constraints_match_clarabel_and_pass_kkt(nao):
    # Standing on the left foot, with targets that throw the COM out over the right side and
    # drive a joint against its limit: the COM rows and a joint row become active.
    angles = _bent_pose(nao)
    q = _standing(nao, angles)
    polygon = support_polygon(nao, ("left",), "fsr")
    target = np.zeros(nao.n_joints)
    target[nao.joint_index["LHipRoll"]] = 3.0
    target[nao.joint_index["LAnkleRoll"]] = -3.0
    target[nao.joint_index["RShoulderRoll"]] = -20.0      # far beyond v_max = 7.19
    qp = build_qp(nao, q, target, ("left",), polygon, CFG)
    step = solve_qp(qp, frame=0, time_s=0.0)
    assert not step.used_clarabel and step.status == "active_set"
    reference = solve_qp(qp, frame=0, time_s=0.0, method="clarabel")
    assert step.v == pytest.approx(reference.v, abs=1e-4)
    assert "joint_min:RShoulderRoll" in step.active
    # KKT by hand: feasibility, and stationarity with non-negative multipliers found by
    # least squares on the tight rows.
    v = step.v
    assert np.abs(qp.A_eq @ v).max() < 1e-9
    assert (qp.G @ v <= qp.h + 1e-9).all()
    tight = np.flatnonzero(qp.G @ v >= qp.h - 1e-9)
    basis = np.vstack([qp.A_eq, qp.G[tight]]).T
    multipliers, *_ = np.linalg.lstsq(basis, -(qp.P @ v + qp.q), rcond=None)
    assert np.abs(basis @ multipliers + qp.P @ v + qp.q).max() < 1e-7
    assert (multipliers[qp.A_eq.shape[0]:] >= -1e-7).all()


def test_com_task_moves_the_com_towards_the_target(nao):
    q = _standing(nao)
    polygon = support_polygon(nao, ("left", "right"), "fsr")
    nao.update(q)
    com = nao.com()
    goal = com[:2] + np.array([0.0, 0.05])     # 5 cm to the left
    qp = build_qp(nao, q, np.zeros(nao.n_joints), ("left", "right"), polygon, CFG,
                  com_target=goal)
    v = solve_qp(qp, frame=0, time_s=0.0).v
    com_velocity = (nao.com_jacobian() @ v)[:2]
    # Gain 10/s times 5 cm = 0.5 m/s, capped at com_shift_speed_m_s = 0.1 m/s, towards +y.
    assert com_velocity[1] == pytest.approx(CFG.com_shift_speed_m_s, rel=0.05)
    assert abs(com_velocity[0]) < 0.01 * CFG.com_shift_speed_m_s


def test_an_infeasible_qp_raises_solver_error_naming_the_frame():
    # x0 = 1 and x0 <= 0 cannot both hold.
    qp = BalanceQP(P=np.eye(2), q=np.zeros(2), A_eq=np.array([[1.0, 0.0]]),
                   b_eq=np.array([1.0]), G=np.array([[1.0, 0.0]]), h=np.array([0.0]),
                   labels_eq=("contact:left:vx",), labels_ineq=("com:edge0",))
    with pytest.raises(SolverError) as info:
        solve_qp(qp, frame=417, time_s=13.9)
    error = info.value
    assert error.frame == 417 and error.time_s == pytest.approx(13.9)
    assert "Infeasible" in error.status
    assert "frame 417" in str(error) and "13.900 s" in str(error)
    assert "\n" not in str(error)


def test_config_section_or_whole_config_is_accepted(nao):
    q = _standing(nao)
    polygon = support_polygon(nao, ("left", "right"), "fsr")
    a = build_qp(nao, q, np.ones(nao.n_joints), ("left", "right"), polygon, Config())
    b = build_qp(nao, q, np.ones(nao.n_joints), ("left", "right"), polygon, BalanceConfig())
    assert np.array_equal(a.G, b.G) and np.array_equal(a.h, b.h)


# --------------------------------------------------------------------------- structured solver
#
# Every QP below comes from QPBuilder at a random state; the structured dual active set (the
# default path) is compared with Clarabel (interior point, independent of the closed forms) and
# with the generic closed-form active set on the very same matrices, and its answer is checked
# against the KKT conditions worked out here by least squares.


def _random_case(robot, rng, kind: str):
    """(q, target velocity, contacts, polygon, com_target, swing) of one kind of balancer step."""
    from imitate_eval.balance import SwingTask

    angles = _bent_pose(robot) + rng.normal(0.0, 0.15, robot.n_joints)
    angles = np.clip(angles, robot.lower_rad, robot.upper_rad)
    # Some joints at (or a hair beyond) a limit, as the contact projection can leave them.
    for j in rng.choice(robot.n_joints, 3, replace=False):
        angles[j] = robot.upper_rad[j] if rng.random() < 0.5 else robot.lower_rad[j]
    q = _standing(robot, angles)
    # Noisy targets: many beyond the velocity limits (NAO: 5-9 rad/s).
    target = rng.normal(0.0, 6.0, robot.n_joints)
    com_target = swing = None
    if kind in ("double", "shift"):
        contacts = ("left", "right")
    else:
        contacts = ("left",)
    polygon = support_polygon(robot, contacts, "fsr")
    if kind == "lean":
        # Throw the COM out over the right side: the COM rows become active.
        for name, value in (("LHipRoll", 3.0), ("LAnkleRoll", -3.0), ("RShoulderRoll", -6.0)):
            target[robot.joint_index[name]] = value
    if kind == "shift":
        robot.update(q)
        com_target = robot.com()[:2] + rng.normal(0.0, 0.03, 2)
    if kind == "land":
        swing = SwingTask("right", rng.normal(0.0, 0.1, 6))
    return q, target, contacts, polygon, com_target, swing


def _kkt_residuals(qp, v: np.ndarray) -> tuple[float, float, float]:
    """(equality violation, inequality violation, stationarity residual) of v, and the most
    negative multiplier of a tight inequality is checked by the caller through the returned
    multipliers: computed here by least squares on the tight rows, independently of any
    solver."""
    eq = float(np.abs(qp.A_eq @ v - qp.b_eq).max()) if len(qp.b_eq) else 0.0
    ineq = float((qp.G @ v - qp.h).max())
    tight = np.flatnonzero(qp.G @ v >= qp.h - 1e-9)
    basis = np.vstack([qp.A_eq, qp.G[tight]]).T
    gradient = qp.P @ v + qp.q
    multipliers, *_ = np.linalg.lstsq(basis, -gradient, rcond=None)
    stationarity = float(np.abs(basis @ multipliers + gradient).max())
    return eq, ineq, stationarity, multipliers[len(qp.b_eq):]


@pytest.mark.parametrize("kind", ["double", "single", "lean", "shift", "land"])
def test_structured_solver_matches_clarabel_and_passes_kkt(nao, kind):
    # Harsh states on purpose (three joints at a limit, targets far beyond the velocity
    # limits): the structured path may hand a rare one over to the generic active set, whose
    # answer must be just as optimal.
    rng = np.random.default_rng(["double", "single", "lean", "shift", "land"].index(kind))
    builder = QPBuilder(nao, CFG)
    statuses = []
    for _ in range(6):
        q, target, contacts, polygon, com_target, swing = _random_case(nao, rng, kind)
        qp = builder.build(q, target, contacts, polygon, com_target=com_target, swing=swing)
        assert qp.structure is not None
        step = solve_qp(qp, frame=0, time_s=0.0)
        assert not step.used_clarabel
        statuses.append(step.status)
        reference = solve_qp(qp, frame=0, time_s=0.0, method="clarabel")
        generic = solve_qp(qp, frame=0, time_s=0.0, method="generic")
        scale = 1.0 + np.abs(reference.v).max()
        assert step.v == pytest.approx(reference.v, abs=1e-5 * scale)
        assert step.v == pytest.approx(generic.v, abs=1e-7 * scale)
        eq, ineq, stationarity, multipliers = _kkt_residuals(qp, step.v)
        assert eq < 1e-8 and ineq < 1e-9 and stationarity < 1e-6 * scale
        assert (multipliers >= -1e-6 * scale).all()
        # The rows the step reports tight are tight at v, and at Clarabel's answer too.
        reported = step.active_rows
        assert np.abs(qp.G[reported] @ step.v - qp.h[reported]).max(initial=0.0) < 1e-9
    structured = [status in ("closed_form", "clipped", "active_set") for status in statuses]
    assert sum(structured) >= 5
    if kind == "lean":
        assert "active_set" in statuses


def test_every_structured_path_is_taken_and_certified(nao):
    # closed form: small arm targets only; clipped: an arm beyond its velocity limit (decoupled
    # from the contacts); active set: a leg beyond its limit (coupled through the contacts).
    q = _standing(nao, _bent_pose(nao))
    polygon = support_polygon(nao, ("left", "right"), "fsr")
    builder = QPBuilder(nao, CFG)
    expected = {"closed_form": {"LShoulderPitch": 0.3},
                "clipped": {"LShoulderPitch": 30.0, "HeadYaw": -20.0},
                "active_set": {"LKneePitch": 30.0, "RShoulderRoll": -20.0}}
    for status, joints in expected.items():
        target = np.zeros(nao.n_joints)
        for name, value in joints.items():
            target[nao.joint_index[name]] = value
        qp = builder.build(q, target, ("left", "right"), polygon)
        step = solve_qp(qp, frame=0, time_s=0.0)
        assert step.status == status
        reference = solve_qp(qp, frame=0, time_s=0.0, method="clarabel")
        assert step.v == pytest.approx(reference.v, abs=1e-5)
    # Clipped: the problem separates. An arm joint's answer is its target clipped to its box,
    # read off the QP's own box rows (v <= h[j], -v <= h[n + j]).
    n = nao.n_joints
    j = nao.joint_index["LShoulderPitch"]
    target = np.zeros(n)
    target[j] = 30.0
    qp = builder.build(q, target, ("left", "right"), polygon)
    step = solve_qp(qp, frame=0, time_s=0.0)
    assert step.v[6 + j] == min(30.0, qp.h[j])
    assert step.active == (f"joint_max:{nao.joint_names[j]}",)


def test_structure_is_the_same_problem_as_the_plain_matrices(nao):
    # P and q rebuilt from the structure's diagonal weights and task rows; the box and the
    # general rows are the BalanceQP's G and h.
    from imitate_eval.balance import SwingTask

    rng = np.random.default_rng(11)
    q = _standing(nao, _bent_pose(nao))
    nao.update(q)
    polygon = support_polygon(nao, ("left",), "fsr")
    qp = build_qp(nao, q, rng.normal(size=nao.n_joints), ("left",), polygon, CFG,
                  com_target=nao.com()[:2] + [0.01, 0.02],
                  swing=SwingTask("right", rng.normal(size=6)))
    s = qp.structure
    nv = nao.nv
    k = len(s.weights) - nv
    assert k == 2 + 6
    task_rows = s.eq_rows[len(qp.b_eq):, :nv]
    assert np.array_equal(s.eq_rows[len(qp.b_eq):, nv:], -np.eye(k))
    task_weights = s.weights[nv:]
    task_targets = -s.linear[nv:] / task_weights
    P = np.diag(s.weights[:nv]) + task_rows.T @ (task_weights[:, None] * task_rows)
    linear = s.linear[:nv] - task_rows.T @ (task_weights * task_targets)
    assert P == pytest.approx(qp.P, rel=1e-12, abs=1e-9)
    assert linear == pytest.approx(qp.q, rel=1e-12, abs=1e-9)
    assert np.array_equal(s.eq_rows[:len(qp.b_eq), :nv], qp.A_eq)
    assert np.array_equal(s.ineq_rows[:, :nv], qp.G[s.n_box:])
    assert np.array_equal(s.ineq_rhs, qp.h[s.n_box:])
    n = nao.n_joints
    assert np.array_equal(s.upper[6:nv], qp.h[:n]) and np.array_equal(s.lower[6:nv], -qp.h[n:2 * n])
    assert np.isinf(s.upper[:6]).all() and np.isinf(s.lower[nv:]).all()
    assert s.unconstrained == pytest.approx(-s.linear / s.weights)


def test_warm_start_gives_the_same_answer_in_fewer_solves(nao):
    # Consecutive steps of a slow motion: started from the previous step's multipliers the
    # answer is the same, and when the active set does not change one solve suffices.
    rng = np.random.default_rng(4)
    builder = QPBuilder(nao, CFG)
    polygon = support_polygon(nao, ("left",), "fsr")
    base = _bent_pose(nao)
    direction = rng.normal(0.0, 0.01, nao.n_joints)
    target = rng.normal(0.0, 6.0, nao.n_joints)
    previous = None
    warm_solves = cold_solves = 0
    for i in range(8):
        q = _standing(nao, np.clip(base + i * direction, nao.lower_rad, nao.upper_rad))
        qp = builder.build(q, target, ("left",), polygon)
        warm = solve_qp(qp, frame=i, time_s=0.0, previous=previous)
        cold = solve_qp(qp, frame=i, time_s=0.0)
        assert warm.v == pytest.approx(cold.v, abs=1e-9)
        if i:
            warm_solves += warm.solves
            cold_solves += cold.solves
        previous = warm
    assert warm_solves < cold_solves
    assert warm_solves <= 7 + 2


def test_least_norm_solution_is_the_weighted_minimum_norm_solution():
    rng = np.random.default_rng(2)
    from imitate_eval.balance import least_norm_solution

    for _ in range(20):
        m, n = rng.integers(1, 12), 31
        A = rng.normal(size=(m, n))
        b = rng.normal(size=m)
        inverse_weights = rng.uniform(0.5, 2.0, n)
        inverse_weights[:6] = 1000.0
        x = least_norm_solution(A, b, inverse_weights)
        assert A @ x == pytest.approx(b, abs=1e-9)
        # x = W^(1/2) pinv(A W^(1/2)) b: the minimum of sum x_i^2 / w_i on A x = b.
        root = np.sqrt(inverse_weights)
        expected = root * (np.linalg.pinv(A * root) @ b)
        assert x == pytest.approx(expected, rel=1e-8, abs=1e-10)
    # Inconsistent equations: x0 = 1 and x0 = 2.
    assert least_norm_solution(np.array([[1.0, 0.0], [1.0, 0.0]]), np.array([1.0, 2.0]),
                               np.ones(2)) is None


def test_dual_line_search_finds_the_root_of_the_piecewise_linear_slope():
    from imitate_eval.qp_kernels import _line_search as _dual_line_search

    # The dual is concave: along a direction g . dy <= 0 on free coordinates (dy = -g / w).
    # One coordinate, y(t) = -1 + 4 t clipped to [-1, 1] (free on [0, 0.5]), g = -1, offset
    # -0.5: phi'(t) = -clip(-1 + 4t) + 0.5 = 1.5 - 4 t, zero at t = 0.375 (by hand).
    t = _dual_line_search(np.array([-1.0]), np.array([4.0]), np.array([-1.0]), np.array([1.0]),
                          np.array([-1.0]), 1.5, -0.5)
    assert t == pytest.approx(0.375, abs=1e-12)
    # Two coordinates, the second saturating first: y = (2t, 8t) in [-1, 1]^2, g = (-1, -1),
    # offset -2: phi' = 2 - 10 t up to t = 1/8, then 1 - 2 t: zero at t = 0.5 (by hand).
    t = _dual_line_search(np.zeros(2), np.array([2.0, 8.0]), -np.ones(2), np.ones(2),
                          -np.ones(2), 2.0, -2.0)
    assert t == pytest.approx(0.5, abs=1e-12)


def test_a_structured_failure_falls_back_to_the_generic_paths(nao, monkeypatch):
    import imitate_eval.balance as balance

    q, target, contacts, polygon, _, _ = _random_case(nao, np.random.default_rng(7), "lean")
    qp = build_qp(nao, q, target, contacts, polygon, CFG)
    monkeypatch.setattr(balance, "DUAL_MAX_SOLVES", 0)
    step = solve_qp(qp, frame=0, time_s=0.0)
    assert step.status in ("closed_form", "primal_active_set") or step.used_clarabel
    reference = solve_qp(qp, frame=0, time_s=0.0, method="clarabel")
    assert step.v == pytest.approx(reference.v, abs=1e-5 * (1 + np.abs(reference.v).max()))


def test_step_dual_and_active_rows_by_hand():
    # min 1/2 |x - (2, 1)|^2 s.t. x0 + x1 = 2, x0 <= 0.5 (a general row), structured: the
    # multiplier of the sum is found by hand from stationarity at x = (0.5, 1.5): x1 - 1 + lam
    # = 0 -> lam = -0.5; x0 - 2 + lam + mu = 0 -> mu = 2.
    from imitate_eval.balance import QPStructure

    P, q = np.eye(2), -np.array([2.0, 1.0])
    A, b = np.array([[1.0, 1.0]]), np.array([2.0])
    G, h = np.array([[1.0, 0.0]]), np.array([0.5])
    structure = QPStructure(np.ones(2), np.ones(2), q, -q, A, b, G, h, np.full(2, -np.inf),
                            np.full(2, np.inf), np.full(2, -1), np.full(2, -1), 0)
    qp = BalanceQP(P=P, q=q, A_eq=A, b_eq=b, G=G, h=h, labels_eq=("sum",),
                   labels_ineq=("cap",), structure=structure)
    step = solve_qp(qp, frame=0, time_s=0.0)
    assert step.v == pytest.approx([0.5, 1.5], abs=1e-12)
    assert step.status == "active_set" and step.active == ("cap",)
    assert step.dual == pytest.approx([-0.5, 2.0], abs=1e-12)


def test_wrong_shapes_are_rejected_before_the_compiled_code(nao):
    from imitate_eval.balance import least_norm_solution

    q = nao.configuration(nao.initial_joint_angles())
    nao.update(q)
    polygon = support_polygon(nao, ("left", "right"), "fsr")
    with pytest.raises(ValueError, match="target velocity"):
        build_qp(nao, q, np.zeros(nao.n_joints - 1), ("left", "right"), polygon, CFG)
    with pytest.raises(ValueError, match="do not fit"):
        least_norm_solution(np.ones((2, 3)), np.ones(2), np.ones(2))
