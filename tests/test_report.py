"""The run report: Table 1 on hand-made frames, deterministic rebuilds, clear failures."""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pytest

from imitate_eval import report
from imitate_eval.errors import RunDirectoryError

LINKS = ("LUpperArm", "RUpperArm", "LLowerArm", "RLowerArm", "LThigh", "RThigh", "LTibia",
         "RTibia", "Torso", "Head")


def hand_frames() -> pd.DataFrame:
    """Six frames, one phase change each; errors chosen so mean and max are known by hand."""
    modes = ["double", "double", "switch", "single", "single", "walking"]
    n = len(modes)
    human = np.zeros(n)
    frames = {"frame": np.arange(n), "time_s": np.arange(n) / 30.0, "mode": modes,
              "support": ["both", "both", "both", "right", "right", "both"],
              "valid": [True] * n}
    # |robot - human| per frame for four joints:
    errors = {
        "LHipPitch": [0.0, 0.1, 0.6, 0.2, 0.0, 0.1],      # max 0.6 in the switch -> "*"
        "RShoulderPitch": [0.3, 0.0, 0.1, 0.0, 0.2, 0.0],  # max 0.3 in double support -> D
        "RKneePitch": [0.0, 0.0, 0.0, 0.1, 0.4, 0.0],      # max 0.4 in single support -> S
        "HeadYaw": [0.0, 0.0, 0.0, 0.0, 0.0, 0.5],         # max 0.5 walking -> W, not a key joint
    }
    for joint, err in errors.items():
        frames[f"target_{joint}"] = human
        frames[f"human_{joint}"] = human
        # Alternate the sign: the table takes the absolute error.
        frames[f"robot_{joint}"] = human + np.asarray(err) * (-1) ** np.arange(n)
    frames["human_RKneePitch"] = np.where(np.arange(n) == 4, np.nan, 0.0)  # the 0.4 is missing
    frames["true_LHipPitch"] = np.full(n, 0.01)
    frames["wbf"] = np.array([0.99, 0.98, 0.95, 0.96, 0.97, 0.99])
    frames["llf"] = np.array([1.0, 0.99, 0.97, 0.99, 0.99, 1.0])
    for k, link in enumerate(LINKS):
        frames[f"wbf_{link}"] = frames["wbf"] - 0.001 * k
        frames[f"llf_{link}"] = frames["llf"] - 0.001 * k
    return pd.DataFrame(frames)


def test_joint_error_table_by_hand():
    table = report.joint_error_table(hand_frames()).set_index("joint")
    # Key joints first, in the paper's Table-1 order, then the others.
    assert list(table.index) == ["LHipPitch", "RShoulderPitch", "RKneePitch", "HeadYaw"]
    assert list(report.joint_error_table(hand_frames()).columns)[:4] == [
        "joint", "mean_abs_error_rad", "max_abs_error_rad", "max_phase"]
    assert table.loc["LHipPitch", "mean_abs_error_rad"] == pytest.approx(1.0 / 6)
    assert table.loc["LHipPitch", "max_abs_error_rad"] == pytest.approx(0.6)
    assert table.loc["LHipPitch", "max_phase"] == "*"
    assert table.loc["RShoulderPitch", "max_abs_error_rad"] == pytest.approx(0.3)
    assert table.loc["RShoulderPitch", "max_phase"] == "D"
    assert table.loc["HeadYaw", "max_phase"] == "W"
    # RKneePitch: the frame with 0.4 has no human angle; 0.1 in single support remains.
    assert table.loc["RKneePitch", "max_abs_error_rad"] == pytest.approx(0.1)
    assert table.loc["RKneePitch", "mean_abs_error_rad"] == pytest.approx(0.1 / 5)
    assert table.loc["RKneePitch", "max_phase"] == "S"
    assert table.loc["RKneePitch", "frames_skipped"] == 1
    assert table.loc["RKneePitch", "frames_compared"] == 5
    assert table.loc["LHipPitch", "frames_skipped"] == 0


def test_joint_without_any_comparable_frame():
    frames = hand_frames()
    frames["human_LHipPitch"] = np.nan
    row = report.joint_error_table(frames).set_index("joint").loc["LHipPitch"]
    assert math.isnan(row["mean_abs_error_rad"]) and math.isnan(row["max_abs_error_rad"])
    assert row["max_phase"] == "" and row["frames_skipped"] == 6


def test_unknown_mode_names_the_row():
    frames = hand_frames()
    frames.loc[3, "mode"] = "hopping"
    with pytest.raises(RunDirectoryError, match="row 3: mode 'hopping'"):
        report.joint_error_table(frames)


def test_truth_errors_by_hand():
    truth = report.truth_error_table(hand_frames()).set_index("joint")
    assert list(truth.index) == ["LHipPitch"]
    assert truth.loc["LHipPitch", "mapping_mean_abs_error_rad"] == pytest.approx(0.01)
    # robot = +-err: |robot - 0.01| over the six frames.
    err = np.array([0.0, 0.1, 0.6, 0.2, 0.0, 0.1]) * (-1) ** np.arange(6)
    assert truth.loc["LHipPitch", "robot_max_abs_error_rad"] == pytest.approx(
        np.abs(err - 0.01).max())


def test_phase_similarity_table_by_hand():
    phases = report.phase_similarity_table(hand_frames()).set_index("phase")
    assert phases.loc["double", "mean_wbf"] == pytest.approx(0.985)
    assert phases.loc["single", "min_llf"] == pytest.approx(0.99)
    assert phases.loc["switch", "frames"] == 1


def write_run(run_dir, frames=None, summary=None):
    run_dir.mkdir(parents=True, exist_ok=True)
    (hand_frames() if frames is None else frames).to_parquet(run_dir / "frames.parquet",
                                                             index=False)
    summary = summary or {
        "session": "hand.parquet", "variant": "galvvj", "robot": "nao", "frames": 6,
        "valid_frames": 6, "mean_wbf": 0.973, "mean_llf": 0.99, "min_wbf": 0.95,
        "min_llf": 0.97, "com_outside_support_steps": 0, "mapping_us_per_frame": 1.23,
        "settings": {"modes": {"h0_m": 0.05}, "balance": {"dt_s": 0.02}},
        "versions": {"imitate_eval": "0.1.0", "numpy": "9.9", "pinocchio": "4.1.0"}}
    (run_dir / "summary.json").write_text(json.dumps(summary), encoding="utf-8")
    return run_dir


def test_rebuild_is_deterministic_and_complete(tmp_path):
    run_dir = write_run(tmp_path / "run")
    path = report.rebuild_report(run_dir)
    assert path == run_dir / "report.md"
    first = {name: (run_dir / name).read_bytes() for name in
             ("report.md", "joint_errors.csv", *report.FIGURES)}
    report.rebuild_report(run_dir)
    for name, content in first.items():
        assert (run_dir / name).read_bytes() == content, f"{name} changed on rebuild"
    for name in report.FIGURES:
        assert first[name].startswith(b"\x89PNG")
        assert b"Software" not in first[name] and b"matplotlib" not in first[name]

    text = first["report.md"].decode()
    assert "| numpy | 9.9 |" in text and "| pinocchio | 4.1.0 |" in text
    assert "| robot | nao |" in text and "| modes | h0_m | 0.05 |" in text
    for name in report.FIGURES:
        assert f"]({name})" in text
    assert "1.23" not in text            # timings vary between runs: only in summary.json
    assert "| LHipPitch | 1.6667e-01 | 6.0000e-01 | \\* |" in text
    assert "Error against the ground truth" in text

    table = pd.read_csv(run_dir / "joint_errors.csv", keep_default_na=False)
    assert list(table.columns[:4]) == ["joint", "mean_abs_error_rad", "max_abs_error_rad",
                                       "max_phase"]
    assert list(table["max_phase"]) == ["*", "D", "S", "W"]


def test_report_without_ground_truth_has_no_truth_section():
    frames = hand_frames().drop(columns=["true_LHipPitch"])
    text = report.report_markdown(frames, {"robot": "nao"})
    assert "Error against the ground truth" not in text
    assert "| robot | nao |" in text and "| numpy | n/a |" in text


def test_trajectories_with_a_joint_not_driven(tmp_path):
    frames = hand_frames()   # most key joints are absent: drawn as "not driven", no failure
    path = report.plot_trajectories(frames, "left", tmp_path / "left.png")
    assert path.read_bytes().startswith(b"\x89PNG")
    with pytest.raises(ValueError, match="side"):
        report.plot_trajectories(frames, "middle", tmp_path / "x.png")


#: A Romeo-like run: the robot names joints after their motion in their own link's frame, so
#: its LElbowYaw bends the elbow (the role NAO's LElbowRoll plays) and its LElbowRoll is the
#: upper arm's twist; summary.json says which role each joint plays.
ROMEO_ROLES = {"LShoulderYaw": "LShoulderRoll", "LElbowYaw": "LElbowRoll",
               "LElbowRoll": "LElbowYaw"}


def romeo_like_frames() -> pd.DataFrame:
    frames = hand_frames()
    n = len(frames)
    for joint, error in (("LShoulderYaw", 0.05), ("LElbowYaw", 0.2), ("LElbowRoll", 0.7)):
        frames[f"target_{joint}"] = 0.0
        frames[f"human_{joint}"] = 0.0
        frames[f"robot_{joint}"] = np.full(n, error)
        frames[f"true_{joint}"] = 0.0
    return frames


def test_table_1_goes_by_role_with_the_robots_own_names():
    table = report.joint_error_table(romeo_like_frames(), ROMEO_ROLES)
    # The key roles in Table-1 order: LShoulderRoll is played by LShoulderYaw, LElbowRoll by
    # LElbowYaw; Romeo's LElbowRoll (the twist, NAO's ElbowYaw) is no key joint.
    assert list(table["joint"]) == ["LShoulderYaw", "LElbowYaw", "LHipPitch", "RShoulderPitch",
                                    "RKneePitch", "HeadYaw", "LElbowRoll"]
    rows = table.set_index("joint")
    assert rows.loc["LElbowYaw", "role"] == "LElbowRoll"
    assert rows.loc["LElbowRoll", "role"] == "LElbowYaw"
    assert rows.loc["LHipPitch", "role"] == "LHipPitch"
    assert rows.loc["LElbowYaw", "mean_abs_error_rad"] == pytest.approx(0.2)
    truth = report.truth_error_table(romeo_like_frames(), ROMEO_ROLES)
    assert list(truth["joint"]) == ["LShoulderYaw", "LElbowYaw", "LHipPitch", "LElbowRoll"]
    assert (truth["frames_compared"] > 0).all()
    text = report.report_markdown(romeo_like_frames(), {"robot": "romeo",
                                                        "joint_roles": ROMEO_ROLES})
    assert "| LElbowYaw | LElbowRoll | 2.0000e-01 |" in text


def test_the_trajectory_panels_show_the_joint_playing_each_key_role():
    frames = romeo_like_frames()
    left = report._side_joints("left", frames, ROMEO_ROLES)
    assert left == ("LShoulderPitch", "LShoulderYaw", "LElbowYaw", "LHipRoll", "LHipPitch",
                    "LKneePitch")
    assert report.joint_label("LShoulderYaw", ROMEO_ROLES) == "LShoulderYaw (LShoulderRoll)"
    assert report.joint_label("LHipPitch", ROMEO_ROLES) == "LHipPitch"
    # Without roles (a NAO run, or one made before them) every joint plays its own name.
    assert report._side_joints("left", frames, None)[1:3] == ("LShoulderRoll", "LElbowRoll")


@pytest.mark.parametrize("missing", ["frames.parquet", "summary.json"])
def test_missing_file_is_a_clear_error(tmp_path, missing):
    run_dir = write_run(tmp_path / "run")
    (run_dir / missing).unlink()
    with pytest.raises(RunDirectoryError, match=f"missing {missing}") as info:
        report.rebuild_report(run_dir)
    assert str(run_dir / missing) in str(info.value)
    assert not (run_dir / "report.md").exists()


def test_missing_folder_and_column_and_bad_json(tmp_path):
    with pytest.raises(RunDirectoryError, match="no such folder"):
        report.rebuild_report(tmp_path / "nowhere")
    run_dir = write_run(tmp_path / "run", hand_frames().drop(columns=["llf"]))
    with pytest.raises(RunDirectoryError, match="column 'llf' is missing"):
        report.rebuild_report(run_dir)
    run_dir = write_run(tmp_path / "run2")
    (run_dir / "summary.json").write_text("{not json", encoding="utf-8")
    with pytest.raises(RunDirectoryError, match="summary.json.*JSON"):
        report.rebuild_report(run_dir)


def test_cli_report_command(tmp_path):
    from typer.testing import CliRunner

    from imitate_eval.cli import app

    run_dir = write_run(tmp_path / "run")
    ok = CliRunner().invoke(app, ["report", str(run_dir)])
    assert ok.exit_code == 0 and "report.md" in ok.output
    (run_dir / "frames.parquet").unlink()
    bad = CliRunner().invoke(app, ["report", str(run_dir)])
    assert bad.exit_code == 1
    assert "missing frames.parquet" in bad.output and "Traceback" not in bad.output
