"""The kinematics snapshot against Pinocchio's own frame Jacobians and placements, and against
finite differences of the robot's forward kinematics."""

from __future__ import annotations

import numpy as np
import pinocchio
import pytest

from imitate_eval.kinematics import Kinematics, KinematicsEvaluator
from imitate_eval.robot import load_robot

SIDES = ("left", "right")


@pytest.fixture(scope="module")
def nao():
    return load_robot("nao")


def _random_configuration(robot, rng):
    return robot.configuration(rng.uniform(robot.lower_rad, robot.upper_rad),
                               rng.normal(size=3), pinocchio.rpy.rpyToMatrix(*rng.normal(size=3)))


def test_the_snapshot_is_pinocchios_frame_jacobians_placements_and_com(nao):
    # The compiled pass turns data.J into the soles' LOCAL_WORLD_ALIGNED Jacobians, folded onto
    # the independent coordinates (NAO's RHipYawPitch onto LHipYawPitch): the same numbers as
    # Pinocchio's getFrameJacobian times Robot.velocity_map, bit for bit.
    evaluator = KinematicsEvaluator(nao)
    rng = np.random.default_rng(0)
    soles = tuple(nao.sole_frames[side] for side in SIDES)
    for _ in range(50):
        q = _random_configuration(nao, rng)
        snapshot = evaluator.at(q)
        nao.update(q)
        assert np.array_equal(snapshot.jacobians, nao.frame_jacobians(soles, com=True))
        assert np.array_equal(snapshot.sole_placements, nao.frame_placements(soles))
        assert np.array_equal(snapshot.com_m, nao.com())
        for side in SIDES:
            rotation, position = nao.frame_pose(nao.sole_frames[side])
            assert np.array_equal(snapshot.sole_pose(side)[0], rotation)
            assert np.array_equal(snapshot.sole_pose(side)[1], position)
            assert np.array_equal(snapshot.sole_jacobian(side),
                                  nao.frame_jacobian(nao.sole_frames[side]))
        assert np.array_equal(snapshot.com_jacobian, nao.com_jacobian())
        # The two halves the projection uses give the same snapshot.
        halves = evaluator.finish(q, evaluator.sole_placements(q))
        for a, b in zip(halves, snapshot, strict=True):
            assert np.array_equal(a, b)


def test_the_jacobians_are_the_derivatives_of_the_sole_poses_and_the_com(nao):
    # Finite differences of the snapshots themselves: position rows against the change of the
    # sole origins and of the COM, angular rows against the rotation's change (log3).
    evaluator = KinematicsEvaluator(nao)
    rng = np.random.default_rng(1)
    eps = 1e-6
    for _ in range(5):
        q = _random_configuration(nao, rng)
        v = rng.normal(size=nao.nv)
        snapshot = evaluator.at(q)
        plus = evaluator.at(nao.integrate(q, v, eps))
        minus = evaluator.at(nao.integrate(q, v, -eps))
        for side in SIDES:
            linear = (plus.sole_pose(side)[1] - minus.sole_pose(side)[1]) / (2 * eps)
            angular = pinocchio.log3(plus.sole_pose(side)[0] @ minus.sole_pose(side)[0].T) / (
                2 * eps)
            assert snapshot.sole_jacobian(side) @ v == pytest.approx(
                np.concatenate([linear, angular]), rel=1e-6, abs=1e-7)
        assert snapshot.com_jacobian @ v == pytest.approx((plus.com_m - minus.com_m) / (2 * eps),
                                                          rel=1e-6, abs=1e-8)


def test_a_snapshot_keeps_its_numbers_when_the_robot_moves_on(nao):
    # Its arrays are its own: later snapshots, and updates of the robot object, change nothing.
    evaluator = KinematicsEvaluator(nao)
    rng = np.random.default_rng(2)
    q = _random_configuration(nao, rng)
    snapshot = evaluator.at(q)
    kept = Kinematics(*(np.array(field) for field in snapshot))
    for _ in range(3):
        other = _random_configuration(nao, rng)
        evaluator.at(other)
        evaluator.sole_placements(other)
        nao.update(other)
    for a, b in zip(snapshot, kept, strict=True):
        assert np.array_equal(a, b)


def test_the_placement_table_is_pinocchios_placements_and_the_batches_unchanged():
    # The view of data.oMf reads every frame's placement where Pinocchio wrote it; the batch
    # methods read through it give, bit for bit, what copying each frame's own views gives.
    from imitate_eval.kinematics import placement_table

    fast, plain = load_robot("nao"), load_robot("nao")
    plain._batch_placements = None            # the frame-by-frame copies
    model, data = fast.model, fast.model.createData()
    table = placement_table(model, data)
    assert table is not None and table.shape == (model.nframes, 12)
    assert not table.flags.writeable
    rng = np.random.default_rng(7)
    q_batch = np.array([_random_configuration(fast, rng) for _ in range(6)])
    for q in q_batch:
        pinocchio.framesForwardKinematics(model, data, fast.full_configuration(q))
        for i in range(model.nframes):
            placement = data.oMf[i]
            assert table[i, :9].reshape(3, 3, order="F").tobytes() == \
                np.ascontiguousarray(placement.rotation).tobytes()
            assert table[i, 9:].tobytes() == np.asarray(placement.translation).tobytes()
    assert fast.keypoints_batch(q_batch).tobytes() == plain.keypoints_batch(q_batch).tobytes()
    for a, b in zip(fast.link_rotations_and_sole_poses_batch(q_batch),
                    plain.link_rotations_and_sole_poses_batch(q_batch), strict=True):
        if isinstance(a, dict):
            assert a.keys() == b.keys()
            assert all(a[k].tobytes() == b[k].tobytes() for k in a)
        else:
            assert a.tobytes() == b.tobytes()
