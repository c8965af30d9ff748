"""`imitate-eval map` end to end: the run directory of the command-line contract."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from imitate_eval import report
from imitate_eval.cli import app
from imitate_eval.config import config_from_dict
from imitate_eval.pipeline import run_pipeline
from imitate_eval.robot import load_robot
from imitate_eval.synth import synthesize

REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO / "datasets" / "synthetic" / "experiment1_average.parquet"
PAPER_KEY_JOINTS = ("LShoulderPitch", "LShoulderRoll", "LElbowRoll", "LHipRoll", "LHipPitch",
                    "LKneePitch", "RShoulderPitch", "RShoulderRoll", "RElbowRoll", "RHipRoll",
                    "RHipPitch", "RKneePitch")


@pytest.fixture(scope="module")
def sample_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("runs") / "sample"
    result = CliRunner().invoke(app, ["map", str(SAMPLE), "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert result.output.startswith(f"wrote {out}")
    return out


def test_run_directory_holds_every_contract_file(sample_run):
    for name in ("frames.parquet", "joint_errors.csv", "summary.json", "trajectories_left.png",
                 "trajectories_right.png", "similarity.png", "similarity_links.png",
                 "report.md"):
        assert (sample_run / name).stat().st_size > 0, name
    report = (sample_run / "report.md").read_text()
    for image in ("trajectories_left.png", "similarity.png", "similarity_links.png"):
        assert f"]({image})" in report


def test_frames_table_has_one_row_per_input_frame_and_the_contract_columns(sample_run):
    session = pd.read_parquet(SAMPLE)
    frames = pd.read_parquet(sample_run / "frames.parquet")
    assert len(frames) == len(session)
    assert frames["frame"].tolist() == session["frame"].tolist()
    for column in ("frame", "time_s", "mode", "support", "valid", "wbf", "llf", "base_x",
                   "base_y", "base_yaw"):
        assert column in frames
    assert set(frames["mode"]) <= {"double", "switch", "single", "walking"}
    assert set(frames["support"]) <= {"both", "left", "right"}
    from imitate_eval.balance_tasks import JOINT_LIMIT_TOL_RAD

    robot = load_robot("nao")
    for joint in PAPER_KEY_JOINTS + ("HeadYaw", "HeadPitch", "LElbowYaw", "RElbowYaw"):
        target, simulated = frames[f"target_{joint}"], frames[f"robot_{joint}"]
        k = robot.joint_names.index(joint)
        # targets are clamped into the limits; the simulated robot stays inside them up to the
        # balancer's documented tolerance (a joint that far past counts as at its limit)
        low, high = robot.lower_rad[k], robot.upper_rad[k]
        assert target.between(low - 1e-12, high + 1e-12).all()
        assert simulated.between(low - JOINT_LIMIT_TOL_RAD, high + JOINT_LIMIT_TOL_RAD).all()
    # the experiment-1 program lifts the left foot: the robot stands on its right foot
    assert "single" in set(frames["mode"]) and "right" in set(frames["support"])


def test_joint_errors_follow_table_1(sample_run):
    table = pd.read_csv(sample_run / "joint_errors.csv")
    assert list(table.columns[:4]) == ["joint", "mean_abs_error_rad", "max_abs_error_rad",
                                       "max_phase"]
    assert tuple(table["joint"][:12]) == PAPER_KEY_JOINTS
    assert set(table["max_phase"]) <= {"D", "S", "*", "W"}
    frames = pd.read_parquet(sample_run / "frames.parquet")
    # recompute rows independently from the evaluated frames (the robot has settled)
    judged = frames[frames["evaluated"]]
    assert 0 < len(judged) < len(frames)
    for joint in ("LKneePitch", "RElbowYaw"):
        row = table.set_index("joint").loc[joint]
        robot, human, target = (judged[f"{p}_{joint}"] for p in ("robot", "human", "target"))
        err = (robot - human).abs()   # these angles stay well inside one turn of each other
        assert row["mean_abs_error_rad"] == pytest.approx(err.mean())
        assert row["max_abs_error_rad"] == pytest.approx(err.max())
        assert row["max_time_s"] == pytest.approx(judged["time_s"].to_numpy()[err.argmax()])
        assert row["limit_mean_abs_error_rad"] == pytest.approx((human - target).abs().mean())
        assert row["tracking_max_abs_error_rad"] == pytest.approx((target - robot).abs().max())
        # the total is at most its two causes (triangle inequality, frame by frame)
        assert row["mean_abs_error_rad"] <= (row["limit_mean_abs_error_rad"]
                                             + row["tracking_mean_abs_error_rad"] + 1e-12)


def test_summary_figures_agree_with_the_frames(sample_run):
    summary = json.loads((sample_run / "summary.json").read_text())
    frames = pd.read_parquet(sample_run / "frames.parquet")
    assert summary["frames"] == len(frames)
    assert summary["valid_frames"] == int(frames["valid"].sum())
    assert summary["robot"] == "nao"
    judged = frames[frames["evaluated"]]
    assert summary["evaluated_frames"] == len(judged)
    assert summary["settling_time_s"] == pytest.approx(judged["time_s"].iloc[0]
                                                       - frames["time_s"].iloc[0])
    assert summary["mean_wbf"] == pytest.approx(judged["wbf"].mean())
    assert summary["min_llf"] == pytest.approx(judged["llf"].min())
    assert summary["mapping_us_per_frame"] > 0
    assert summary["com_outside_support_steps"] == 0
    assert summary["balancer_steps"] == pytest.approx(
        (frames["time_s"].iloc[-1] - frames["time_s"].iloc[0]) / 0.02, abs=2)
    assert frames["com_margin_m"].min() > 0


def test_report_rebuild_reproduces_the_report(sample_run):
    before = (sample_run / "report.md").read_bytes()
    (sample_run / "report.md").unlink()
    result = CliRunner().invoke(app, ["report", str(sample_run)])
    assert result.exit_code == 0, result.output
    assert (sample_run / "report.md").read_bytes() == before


def test_noise_free_demonstrator_is_recovered_exactly_through_the_whole_pipeline():
    from imitate_eval.config import Config, MappingConfig

    synth = synthesize("experiment1", "tall", noise=False)
    # The plain per-frame formulas recover every angle exactly ...
    per_frame = Config(mapping=MappingConfig(temporal_filter="none"))
    result = run_pipeline(synth.session, load_robot("nao"), per_frame)
    assert result.summary["truth_max_abs_error_rad"] < 1e-9
    assert result.summary["valid_frames"] == synth.session.n_frames
    # ... and the default continuity rules too, but where the straight arm leaves ElbowYaw
    # ill-conditioned (it then follows the slow truth only part of the way).
    result = run_pipeline(synth.session, load_robot("nao"))
    assert result.summary["truth_max_abs_error_rad"] < 1e-4
    frames = result.frames
    well = ~frames["ill_conditioned"].to_numpy()
    for name in synth.session.truth_rad:
        error = np.abs(frames[f"target_{name}"] - frames[f"true_{name}"]).to_numpy()
        assert error[well].max() < 1e-9, name


def test_walk_moves_the_robot_base_by_the_demonstrators_step_and_turn():
    synth = synthesize("walk", "average", noise=False)
    dx_true, dy_true = synth.events["displacement_m"]
    turn_true = synth.events["turn_rad"]
    # thresholds below the program's movements; what a walk leaves over is below them
    config = config_from_dict({"modes": {"d0_m": 0.05, "omega0_rad": 0.1}})
    result = run_pipeline(synth.session, load_robot("nao"), config)
    frames = result.frames
    assert "walking" in set(frames["mode"])
    issued = frames[frames["walk_command"] >= 0]
    assert len(issued) == result.summary["walks"] >= 2
    # the commands add up to the displacement the robot's base made (no lost command)
    # (base_yaw also holds the small torso yaw of the balanced posture: millirad)
    assert issued["walk_dyaw_rad"].sum() == pytest.approx(frames["base_yaw"].iloc[-1], abs=2e-3)
    end = frames.iloc[-1]
    assert math.hypot(end["base_x"] - dx_true, end["base_y"] - dy_true) <= 0.05 + 0.01
    assert abs(end["base_yaw"] - turn_true) <= 0.1 + 0.01
    # arms hold the posture of the moment before each walk
    walking = frames["mode"].to_numpy() == "walking"
    starts = np.flatnonzero(walking & ~np.r_[False, walking[:-1]])
    for start in starts:
        stop = start + np.argmin(walking[start:]) if not walking[start:].all() else len(frames)
        held = frames["robot_RShoulderPitch"].to_numpy()[start:stop]
        assert np.ptp(held) < 0.02


def test_bad_session_gives_one_line_and_writes_nothing(tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("frame,SpineBase_x\n0,abc\n")
    out = tmp_path / "run"
    result = CliRunner().invoke(app, ["map", str(bad), "--out", str(out)])
    assert result.exit_code == 1
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("imitate-eval: ") and "bad.csv" in lines[0]
    assert "Traceback" not in result.output
    assert not out.exists()
    assert list(tmp_path.iterdir()) == [bad]


def test_bad_config_is_named_with_section_and_key(tmp_path):
    config = tmp_path / "c.toml"
    config.write_text("[modes]\nh0_m = 2.0\n")
    result = CliRunner().invoke(app, ["map", str(SAMPLE), "--out", str(tmp_path / "r"),
                                      "--config", str(config)])
    assert result.exit_code == 1
    assert "[modes] h0_m = 2.0 is out of range" in result.output
    config.write_text("[modes]\nh1_m = 0.1\n")
    result = CliRunner().invoke(app, ["map", str(SAMPLE), "--out", str(tmp_path / "r"),
                                      "--config", str(config)])
    assert "unknown key [modes] h1_m" in result.output
    assert not (tmp_path / "r").exists()


def test_other_robot_presets_run(tmp_path):
    synth = synthesize("wave", "average", noise=False)
    romeo = load_robot("romeo")
    result = run_pipeline(synth.session, romeo)
    assert len(result.frames) == synth.session.n_frames
    assert result.summary["robot"] == "romeo"
    assert np.isfinite(result.frames["wbf"]).all()
    # every target inside Romeo's own limits, and the simulated robot too (to the QP solver's
    # feasibility tolerance, about 1e-6 rad)
    for k, joint in enumerate(romeo.joint_names):
        for prefix, slack in (("target_", 1e-12), ("robot_", 1e-6)):
            if f"{prefix}{joint}" in result.frames:
                values = result.frames[f"{prefix}{joint}"]
                assert values.between(romeo.lower_rad[k] - slack, romeo.upper_rad[k] + slack).all()
    assert result.summary["com_outside_support_steps"] == 0
    # The NAO-posed truth is compared by role, under Romeo's own joint names: its ShoulderYaw
    # plays ShoulderRoll, its ElbowRoll the twist and its ElbowYaw the bend.
    assert result.summary["truth_robot"] == "nao"
    assert result.summary["joint_roles"]["LElbowYaw"] == "LElbowRoll"
    np.testing.assert_array_equal(result.frames["true_LShoulderYaw"],
                                  synth.session.truth_rad["LShoulderRoll"])
    np.testing.assert_array_equal(result.frames["true_LElbowYaw"],
                                  synth.session.truth_rad["LElbowRoll"])
    assert "true_LShoulderRoll" not in result.frames and "true_HeadYaw" not in result.frames
    roles = report.run_roles(result.summary)
    table = report.joint_error_table(result.frames, roles)
    assert list(table["joint"][:3]) == ["LShoulderPitch", "LShoulderYaw", "LElbowYaw"]
    assert np.isfinite(table["mean_abs_error_rad"]).all() and (table["frames_skipped"] == 0).all()
    truth = report.truth_error_table(result.frames, roles)
    assert len(truth) == len(synth.session.truth_rad) and (truth["frames_compared"] > 0).all()


def _lowest_point_height(points_m, side: str) -> np.ndarray:
    """Camera height of the lower of a side's ankle and foot points (y is up)."""
    from imitate_eval.skeleton import JOINT_INDEX

    ankle, foot = JOINT_INDEX[f"Ankle{side}"], JOINT_INDEX[f"Foot{side}"]
    return np.minimum(points_m[:, ankle, 1], points_m[:, foot, 1])


def test_lift_switches_after_three_loops_and_a_leaping_error_does_not():
    from imitate_eval.config import Config
    from imitate_eval.modes import plan_modes
    from imitate_eval.session import make_session
    from imitate_eval.skeleton import JOINT_INDEX

    session = synthesize("experiment1", "average", noise=False).session
    diff = _lowest_point_height(session.points_m, "Left") - _lowest_point_height(
        session.points_m, "Right")
    first_high = int(np.argmax(diff >= 0.05))
    assert (diff[first_high:first_high + 3] >= 0.05).all()
    # a one-frame leaping error of the left foot 30 frames before the lift
    points = session.points_m.copy()
    leap = first_high - 30
    points[leap, [JOINT_INDEX["AnkleLeft"], JOINT_INDEX["FootLeft"]], 1] += 0.25
    leaping = make_session(points, time_s=session.time_s, frame=session.frame,
                           joint_state=session.joint_state, hand_state=session.hand_state)
    plan = plan_modes(leaping, Config())
    requested = plan.requested_support
    # paper 4.2: three consecutive motion loops (one frame each by default) above h0
    assert (requested[:first_high + 2] == "both").all()
    assert requested[first_high + 2] == "right"
    result = run_pipeline(leaping, load_robot("nao"))
    mode = result.frames["mode"].to_numpy()
    assert (mode[:first_high + 2] == "double").all()
    assert mode[first_high + 2] == "switch"  # centre of mass first moves over the right foot
    single = np.flatnonzero(mode == "single")
    assert single.size and single[0] > first_high + 2
    assert (result.frames["support"].to_numpy()[single] == "right").all()


def test_out_never_replaces_what_is_not_a_run(tmp_path, monkeypatch, sample_run):
    runner = CliRunner()
    # a folder with the user's own files is refused, and its files stay
    own = tmp_path / "mine"
    own.mkdir()
    (own / "notes.txt").write_text("keep me")
    result = runner.invoke(app, ["map", str(SAMPLE), "--out", str(own)])
    assert result.exit_code == 1
    assert "not a run directory" in result.output and "notes.txt" in result.output
    assert (own / "notes.txt").read_text() == "keep me" and len(list(own.iterdir())) == 1
    # a file is refused and left alone
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    result = runner.invoke(app, ["map", str(SAMPLE), "--out", str(a_file)])
    assert result.exit_code == 1 and "names a file" in result.output
    assert a_file.read_text() == "x"
    # an earlier run is replaced as a whole
    earlier = tmp_path / "earlier"
    import shutil

    shutil.copytree(sample_run, earlier)
    (earlier / "report.md").write_text("old")
    result = runner.invoke(app, ["map", str(SAMPLE), "--out", str(earlier)])
    assert result.exit_code == 0, result.output
    assert (earlier / "report.md").read_text() != "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a_file", "earlier", "mine"]
    # but not the current folder ('.', or '' that the shell passes as the same), nor one that
    # holds it: replacing it would pull the folder away from under the user's shell
    (earlier / "report.md").write_text("old")
    monkeypatch.chdir(earlier)
    for out in (".", "", str(tmp_path)):
        result = runner.invoke(app, ["map", str(SAMPLE), "--out", out])
        assert result.exit_code == 1, result.output
        assert result.output.count("\n") == 1 and "--out is the current folder" in result.output
    assert (earlier / "report.md").read_text() == "old"


def test_galvvj_angles_pose_pinocchios_nao_links_exactly_like_the_human_links():
    """The mapping's angle conventions are NAO's: posed at the human skeleton model's angles,
    Pinocchio's forward kinematics of the NAO model puts every limb link in its mother link's
    frame exactly where the human's is (LLF coefficient 1), on an ideal demonstrator."""
    from imitate_eval.mapping import map_session
    from imitate_eval.similarity import evaluate_similarity

    robot = load_robot("nao")
    session = synthesize("experiment1", "broad", noise=False).session
    mapping = map_session(session, robot)
    columns = [robot.joint_names.index(name) for name in mapping.joint_names]
    angles = np.tile(robot.initial_joint_angles(), (session.n_frames, 1))
    angles[:, columns] = mapping.human_rad
    q = np.stack([robot.configuration(a) for a in angles])
    result = evaluate_similarity(robot, q, session.points_m)
    for link in ("LUpperArm", "RUpperArm", "LLowerArm", "RLowerArm", "LThigh", "RThigh",
                 "LTibia", "RTibia"):
        k = result.links.index(link)
        np.testing.assert_allclose(result.llf_links[:, k], 1.0, atol=1e-9, err_msg=link)


def test_fallbacks_are_columns_of_the_frames_and_counts_of_the_summary(sample_run):
    # The shipped sample needs no fallback: every flag False, every count 0; the columns and
    # the counts are those of the simulation's own record (imitate_eval.simulate).
    from imitate_eval.simulate import FALLBACK_COLUMNS

    frames = pd.read_parquet(sample_run / "frames.parquet")
    summary = json.loads((sample_run / "summary.json").read_text())
    for column in FALLBACK_COLUMNS:
        assert frames[column].dtype == bool and not frames[column].any()
    assert summary["fallbacks"] == {"projection_failures": 0, "projection_unconverged": 0,
                                    "limits_released": 0, "joint_limit_violations": 0,
                                    "forced_landings": 0, "clarabel_not_solved": {}}
