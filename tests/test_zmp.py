"""The ZMP of the cart-table model against hand calculations, and the support polygons rebuilt
from a run's frames against the simulation's own."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from imitate_eval import zmp
from imitate_eval.balance import SupportPolygon


def constant_acceleration(time_s, start_m, velocity_m_s, acceleration_m_s2):
    t = np.asarray(time_s)[:, None]
    return start_m + velocity_m_s * t + 0.5 * acceleration_m_s2 * t**2


def test_constant_acceleration_by_hand():
    # Nonuniform frame times (a dropped frame between 0.1 and 0.2 s).
    time_s = np.array([0.0, 0.04, 0.1, 0.2, 0.23, 0.3])
    # a_x = 1.962 m/s^2 = g / 5 at a COM height of 0.3 m puts the ZMP 0.3 / 5 = 6 cm behind the
    # COM projection; a_y = -0.981 = -g / 10 puts it 3 cm to the left of it.
    com = constant_acceleration(time_s, np.array([0.01, -0.02, 0.3]),
                                np.array([0.05, 0.02, 0.0]), np.array([1.962, -0.981, 0.0]))
    acc = zmp.com_acceleration(time_s, com)
    np.testing.assert_allclose(acc, np.tile([1.962, -0.981, 0.0], (6, 1)), atol=1e-9)
    expected = com[:, :2] + np.array([-0.06, 0.03])
    np.testing.assert_allclose(zmp.cart_table_zmp(time_s, com), expected, atol=1e-10)


def test_static_com_gives_its_ground_projection():
    time_s = np.cumsum(np.r_[0.0, np.full(9, 1 / 30)])
    com = np.tile([0.02, -0.01, 0.26], (10, 1))
    np.testing.assert_allclose(zmp.cart_table_zmp(time_s, com), com[:, :2], atol=1e-15)


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(0.005, 0.2), min_size=3, max_size=12),
       st.floats(-5, 5), st.floats(-2, 2))
def test_any_spacing_is_exact_for_a_parabola(steps, acceleration, velocity):
    time_s = np.cumsum(np.r_[0.0, steps])
    x = constant_acceleration(time_s, np.zeros(1), np.array([velocity]), np.array([acceleration]))
    acc = zmp.com_acceleration(time_s, x)
    np.testing.assert_allclose(acc[:, 0], acceleration, atol=1e-6 * (1 + abs(acceleration)))


def test_walking_is_left_out_and_no_difference_spans_it():
    time_s = np.arange(12) / 30.0
    modes = ["double"] * 4 + ["walking"] * 3 + ["single"] * 3 + ["walking"] + ["switch"]
    # A different constant acceleration on each side of the walk, and a jump during it: the
    # differences must see neither the jump nor the other side.
    com = np.where(np.arange(12)[:, None] < 5,
                   constant_acceleration(time_s, np.array([0.0, 0.0, 0.3]), 0.0,
                                         np.array([0.981, 0.0, 0.0])),
                   constant_acceleration(time_s, np.array([0.5, 0.1, 0.3]), 0.0,
                                         np.array([0.0, -1.962, 0.0])))
    segments = zmp.dynamic_segments(modes)
    assert segments.tolist() == [0, 0, 0, 0, -1, -1, -1, 1, 1, 1, -1, 2]
    result = zmp.cart_table_zmp(time_s, com, segments)
    np.testing.assert_allclose(result[:4], com[:4, :2] - [0.03, 0.0], atol=1e-9)
    np.testing.assert_allclose(result[7:10], com[7:10, :2] + [0.0, 0.06], atol=1e-9)
    # Walking frames, and a run of one frame, have no ZMP.
    assert np.isnan(result[[4, 5, 6, 10, 11]]).all()


def test_a_run_of_two_frames_has_no_acceleration():
    acc = zmp.com_acceleration(np.array([0.0, 0.1]), np.zeros((2, 2)))
    assert np.isnan(acc).all()


def test_signed_distances_to_a_unit_square():
    square = SupportPolygon.from_points(np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float))
    points = np.array([[0.5, 0.5], [0.9, 0.5], [1.5, 0.5], [2.0, 2.0], [np.nan, 0.0],
                       [0.5, 0.5]])
    distances = zmp.signed_distances([square] * 5 + [None], points)
    np.testing.assert_allclose(distances[:4], [0.5, 0.1, -0.5, -np.sqrt(2)])
    assert np.isnan(distances[4:]).all()


def test_summary_by_hand():
    frames = pd.DataFrame({
        "time_s": np.arange(8) / 10.0,
        "zmp_margin_m": [0.02, -0.01, -0.03, 0.01, np.nan, -0.005, 0.04, -0.2],
        "evaluated": [True] * 7 + [False],   # the last frame (the worst) is not evaluated
    })
    summary = zmp.zmp_summary(frames)
    assert summary == {
        "zmp_frames": 6, "zmp_outside_support_frames": 3, "zmp_outside_support_episodes": 2,
        "min_zmp_margin_m": pytest.approx(-0.03), "max_zmp_outside_m": pytest.approx(0.03),
        "max_zmp_outside_time_s": pytest.approx(0.2)}
    inside = zmp.zmp_summary(frames.assign(zmp_margin_m=0.01))
    assert inside["zmp_outside_support_frames"] == 0 and inside["max_zmp_outside_m"] == 0.0
    assert inside["max_zmp_outside_time_s"] is None


def test_replayed_polygons_are_the_simulations(tmp_path):
    """The polygons rebuilt from frames.parquet give the simulation's own COM margins, which it
    measured against the polygons it balanced on (walking, single support and both feet)."""
    from imitate_eval.pipeline import run_pipeline
    from imitate_eval.replay import configurations, replay
    from imitate_eval.robot import load_robot
    from imitate_eval.synth import synthesize

    robot = load_robot("nao")
    for program in ("walk", "experiment1"):
        session = synthesize(program, "average", noise=False, duration_scale=0.5).session
        frames = run_pipeline(session, robot).frames
        path = tmp_path / f"{program}.parquet"
        frames.to_parquet(path, index=False)
        frames = pd.read_parquet(path)        # from the file, as `report` reads it
        q = configurations(frames, robot)
        geometry = replay(frames, robot, "fsr", q)
        com = frames[["com_x_m", "com_y_m"]].to_numpy()
        margins = zmp.signed_distances(geometry.polygons, com)
        np.testing.assert_allclose(margins, frames["com_margin_m"], atol=1e-6)
        assert set(frames["support"]) >= ({"both"} if program == "walk" else {"both", "right"})
        # The ZMP columns are the cart-table model of the recorded COM on those polygons.
        segments = zmp.dynamic_segments(frames["mode"])
        expected = zmp.cart_table_zmp(frames["time_s"].to_numpy(),
                                      frames[["com_x_m", "com_y_m", "com_z_m"]].to_numpy(),
                                      segments)
        np.testing.assert_allclose(frames[["zmp_x_m", "zmp_y_m"]], expected, atol=1e-12)
        assert frames.loc[frames["mode"] == "walking", "zmp_x_m"].isna().all()


def test_the_similaritys_sole_poses_rebuild_the_same_geometry():
    """run_pipeline hands the soles' poses of the similarity evaluation to the replay; its own
    forward kinematics gives the same corners, heights, polygons and ZMP margins to the bit."""
    from imitate_eval.pipeline import run_pipeline
    from imitate_eval.replay import replay
    from imitate_eval.robot import load_robot
    from imitate_eval.synth import synthesize

    robot = load_robot("nao")
    for program in ("walk", "experiment1"):
        session = synthesize(program, "slim", seed=3, noise=True, duration_scale=0.4).session
        result = run_pipeline(session, robot)
        q, columns = result.simulation.q, result.columns
        own = replay(columns, robot, "fsr", q, keypoints=False)
        given_poses = replay(columns, robot, "fsr", q, keypoints=False,
                             sole_poses=result.similarity.sole_poses)
        assert own.sole_corners_m.tobytes() == given_poses.sole_corners_m.tobytes()
        assert own.sole_height_m.tobytes() == given_poses.sole_height_m.tobytes()
        for a, b in zip(own.polygons, given_poses.polygons, strict=True):
            for name in ("vertices_m", "normals", "offsets_m"):
                assert getattr(a, name).tobytes() == getattr(b, name).tobytes()
        again = zmp.run_zmp_columns(columns, robot, "fsr", q)    # without the given poses
        assert again["zmp_margin_m"].tobytes() == columns["zmp_margin_m"].tobytes()


def test_a_run_without_base_pose_is_a_clear_error():
    from imitate_eval.errors import RunDirectoryError
    from imitate_eval.replay import configurations
    from imitate_eval.robot import load_robot

    with pytest.raises(RunDirectoryError, match="base_world_x_m.*rerun"):
        configurations(pd.DataFrame({"frame": [0]}), load_robot("nao"))


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(3, 12))
def test_the_fast_hull_is_the_balancers(seed, n):
    from imitate_eval.replay import convex_polygon

    points = np.random.default_rng(seed).random((n, 2))
    try:
        expected = SupportPolygon.from_points(points)
    except ValueError:
        with pytest.raises(ValueError):
            convex_polygon(points)
        return
    polygon = convex_polygon(points)
    for name in ("vertices_m", "normals", "offsets_m"):
        np.testing.assert_allclose(getattr(polygon, name), getattr(expected, name), atol=1e-12)


def test_rounding_all_points_at_once_is_pythons_round():
    # round_points against Python's round(x, 12) to the bit: random coordinates, values at and
    # next to the halves of the last decimal (ties), tiny and signed zeros, large, infinite.
    from imitate_eval.replay import round_points

    rng = np.random.default_rng(11)
    halves = (np.arange(-3000, 3000) + 0.5) / 1e12
    values = np.concatenate([
        rng.normal(scale=0.2, size=50_000), rng.normal(scale=8.0, size=5_000), halves,
        np.nextafter(halves, np.inf), np.nextafter(halves, -np.inf),
        np.arange(-3000, 3000) / 1e12, [0.0, -0.0, 1e-13, -1e-13, 5e-13, -5e-13, 1e5, 9e3,
                                        123.456789012345, np.inf, -np.inf]])
    expected = np.array([round(v, 12) for v in values.tolist()])
    assert round_points(values).tobytes() == expected.tobytes()
    assert round_points(values.reshape(-1, 1)).shape == (len(values), 1)
