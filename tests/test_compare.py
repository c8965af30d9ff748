"""Mapping variants against hand-derived errors, and the compare command's outputs.

The variant tests pose a noise-free demonstrator with synth's forward model whose upper torso
twists by psi about the lower spine (a pure yaw, with shoulders and hips level and in line with
the spine, so that every torso frame is known in closed form):

* the four GA-LVVJ segment frames follow the twist: every angle comes back exactly;
* the single torso frame (SpineBase->SpineShoulder, shoulder line) equals the upper torso frame,
  so the arms come back exactly, but each leg is seen rotated by -psi about the vertical: a thigh
  swung forward by theta with no roll reads HipRoll = atan(sin(psi) tan(theta)) (by hand:
  d = (sin theta, 0, -cos theta) -> R_z(-psi) d, then HipRoll = atan2(d_y, -d_z));
* the world frame is fixed at the first frame (psi = 0, the lower torso): the legs come back
  exactly, but an arm held forward at ShoulderRoll r reads r + psi;
* the IK variant places the robot's elbow on the human's upper-arm direction, and NAO's elbow
  sits 15 mm beside its upper-arm axis (facts sheet §1.2, ElbowOffsetY): with the arm held
  forward, its ShoulderRoll is off by atan(15 / 105).

The compare tests run on real session files with a stand-in for ``pipeline.run_pipeline`` (the
balancer and similarity stages are tested on their own): it maps with the real variants and
reports the real summary keys, so the table, files, failures and exit code are checked.
"""

from __future__ import annotations

import dataclasses
import math
import multiprocessing

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from imitate_eval import pipeline
from imitate_eval.cli import app
from imitate_eval.compare import (
    COLUMNS,
    JOINT_TRUTH_PREFIX,
    across_demonstrators,
    compare_sessions,
    joint_errors,
    parse_variants,
)
from imitate_eval.config import Config
from imitate_eval.errors import ImitateEvalError
from imitate_eval.ingest import write_session
from imitate_eval.mapping import GALVVJ_JOINTS
from imitate_eval.robot import load_robot
from imitate_eval.session import make_session
from imitate_eval.synth import BODY_SHAPES, pose_points, synthesize

PSI_MAX_RAD = 0.4
THETA_RAD = 0.6  # thighs swung forward: HipPitch = -theta
POSE_RAD = {
    "LShoulderPitch": 0.0, "LShoulderRoll": 0.3, "LElbowYaw": -0.5, "LElbowRoll": -0.8,
    "RShoulderPitch": 0.0, "RShoulderRoll": -0.3, "RElbowYaw": 0.5, "RElbowRoll": 0.8,
    "LHipRoll": 0.0, "LHipPitch": -THETA_RAD, "LKneePitch": 0.9,
    "RHipRoll": 0.0, "RHipPitch": -THETA_RAD, "RKneePitch": 0.9,
}


@pytest.fixture(scope="module")
def nao():
    return load_robot("nao")


@pytest.fixture(scope="module")
def twisted():
    """A noise-free demonstrator whose upper torso twists from 0 to PSI_MAX_RAD."""
    shape = dataclasses.replace(BODY_SHAPES["average"], shoulder_forward_m=0.0,
                                shoulder_tilt_m=0.0, hip_forward_m=0.0)
    n = 21
    psi = np.linspace(0.0, PSI_MAX_RAD, n)
    angles = {name: np.full(n, value) for name, value in POSE_RAD.items()}
    points = pose_points(angles, shape, torso_twist_rad=np.column_stack((psi, 0 * psi, 0 * psi)))
    return make_session(points, truth_rad=angles), psi


def _errors(mapping, names=GALVVJ_JOINTS) -> dict[str, np.ndarray]:
    column = {name: j for j, name in enumerate(mapping.joint_names)}
    return {name: np.abs(mapping.target_rad[:, column[name]] - POSE_RAD[name]) for name in names}


def test_galvvj_recovers_the_twisted_demonstrator(nao, twisted):
    session, _ = twisted
    errors = _errors(pipeline.map_targets(session, nao, Config(), "galvvj"))
    assert max(e.max() for e in errors.values()) < 1e-6


def test_single_torso_misreads_the_legs_by_the_twist(nao, twisted):
    session, psi = twisted
    errors = _errors(pipeline.map_targets(session, nao, Config(), "single-torso"))
    bound = np.arctan(np.sin(psi) * np.tan(THETA_RAD))
    for side in "LR":
        np.testing.assert_allclose(errors[f"{side}HipRoll"], bound, atol=1e-6)
    worst = np.max(np.column_stack(list(errors.values())), axis=1)
    assert np.all(worst >= bound - 1e-6)
    assert worst[-1] > 0.25  # atan(sin 0.4 tan 0.6) = 0.2604 rad
    for name in ("LShoulderRoll", "RShoulderRoll", "LElbowRoll", "RElbowRoll"):
        assert errors[name].max() < 1e-6, name  # the single frame is the upper torso frame


def test_world_frame_misreads_the_arms_by_the_twist(nao, twisted):
    session, psi = twisted
    errors = _errors(pipeline.map_targets(session, nao, Config(), "world-frame"))
    for side in "LR":
        np.testing.assert_allclose(errors[f"{side}ShoulderRoll"], psi, atol=1e-6)
    worst = np.max(np.column_stack(list(errors.values())), axis=1)
    assert np.all(worst >= psi - 1e-6) and worst[-1] >= PSI_MAX_RAD - 1e-6
    for name in ("LHipRoll", "RHipRoll", "LHipPitch", "RKneePitch"):
        assert errors[name].max() < 1e-6, name  # the fixed frame is the lower torso frame


def test_ik_shoulder_roll_is_off_by_the_elbow_offset(nao, twisted):
    session, _ = twisted
    mapping = pipeline.map_targets(session, nao, Config(), "ik")
    errors = _errors(mapping, ("LShoulderRoll", "RShoulderRoll", "LShoulderPitch"))
    offset = math.atan2(0.015, 0.105)
    for name in ("LShoulderRoll", "RShoulderRoll"):
        np.testing.assert_allclose(errors[name], offset, atol=1e-3)
    assert errors["LShoulderPitch"].max() < 1e-3


# ------------------------------------------------------------------ the compare command


def standin_run_pipeline(session, robot, config=None, *, variant="galvvj"):
    """The real mapping variants, without balancer and similarity: robot = target."""
    mapping = pipeline.map_targets(session, robot, config or Config(), variant)
    columns = {"frame": session.frame}
    for j, name in enumerate(mapping.joint_names):
        columns[f"target_{name}"] = mapping.target_rad[:, j]
        columns[f"robot_{name}"] = mapping.target_rad[:, j]
        columns[f"human_{name}"] = mapping.human_rad[:, j]
    for name, values in session.truth_rad.items():
        columns[f"true_{name}"] = values
    frames = pd.DataFrame(columns)
    similarity = 1.0 - np.abs(mapping.target_rad - mapping.human_rad).mean(axis=1)
    truth_mean, truth_max = pipeline.truth_errors(frames)
    summary = {"frames": session.n_frames, "valid_frames": int(mapping.valid.sum()),
               "mean_wbf": float(similarity.mean()), "mean_llf": float(similarity.mean()),
               "min_wbf": float(similarity.min()), "min_llf": float(similarity.min()),
               "mapping_us_per_frame": mapping.mapping_us_per_frame,
               "truth_mean_abs_error_rad": None if math.isnan(truth_mean) else truth_mean,
               "truth_max_abs_error_rad": None if math.isnan(truth_max) else truth_max}
    return dataclasses.make_dataclass("Run", ["frames", "summary"])(frames, summary)


@pytest.fixture()
def standin(monkeypatch):
    monkeypatch.setattr(pipeline, "run_pipeline", standin_run_pipeline)


@pytest.fixture(scope="module")
def session_files(tmp_path_factory):
    """Two short synthetic demonstrators with ground truth, one without, one corrupt file."""
    folder = tmp_path_factory.mktemp("sessions")
    paths = []
    for shape in ("average", "tall"):
        session = synthesize("wave", shape, noise=False, duration_scale=0.25).session
        paths.append(write_session(session, folder / f"wave_{shape}.parquet"))
    no_truth = synthesize("wave", "short", noise=False, duration_scale=0.25).session
    no_truth = dataclasses.replace(no_truth, truth_rad={})
    paths.append(write_session(no_truth, folder / "wave_short_untruthed.csv"))
    corrupt = folder / "corrupt.csv"
    corrupt.write_text("this is,not a\nsession,file\n", encoding="utf-8")
    paths.insert(1, corrupt)
    return paths


def test_parse_variants_rejects_unknown_names_listing_the_valid_ones():
    assert parse_variants("galvvj, ik") == ("galvvj", "ik")
    with pytest.raises(ImitateEvalError) as info:
        parse_variants("galvvj,fancy")
    message = info.value.one_line()
    assert "'fancy'" in message and "\n" not in message
    for valid in pipeline.VARIANTS:
        assert valid in message


def test_joint_errors_by_hand():
    frames = pd.DataFrame({"robot_A": [0.0, 1.0], "human_A": [0.5, 1.0],
                           "robot_B": [2.0, np.nan], "human_B": [1.0, 0.0],
                           "target_A": [9.0, 9.0], "human_C": [5.0, 5.0]})
    mean, worst = joint_errors(frames)
    assert mean == pytest.approx((0.5 + 0.0 + 1.0) / 3)
    assert worst == pytest.approx(1.0)
    assert all(math.isnan(v) for v in joint_errors(pd.DataFrame({"robot_A": [1.0]})))


def test_across_demonstrators_mean_and_sample_std_by_hand():
    table = pd.DataFrame([
        {"session": "a", "variant": "galvvj", "mean_wbf": 0.90, "status": "ok"},
        {"session": "b", "variant": "galvvj", "mean_wbf": 0.96, "status": "ok"},
        {"session": "c", "variant": "galvvj", "mean_wbf": 0.10, "status": "x: broken"},
        {"session": "a", "variant": "ik", "mean_wbf": 0.80, "status": "ok"},
    ], columns=list(COLUMNS))
    summary = across_demonstrators(table).set_index("variant")
    assert summary.at["galvvj", "sessions"] == 2
    assert summary.at["galvvj", "mean_wbf_mean"] == pytest.approx(0.93)
    assert summary.at["galvvj", "mean_wbf_std"] == pytest.approx(math.sqrt(2 * 0.03**2))
    assert summary.at["ik", "mean_wbf_mean"] == pytest.approx(0.80)
    assert math.isnan(summary.at["ik", "mean_wbf_std"])


def test_compare_reports_a_corrupt_session_and_completes_the_others(standin, session_files,
                                                                    tmp_path):
    out = tmp_path / "cmp"
    seen = []
    result = compare_sessions(session_files, "galvvj,world-frame,ik", out, jobs=1,
                              progress=lambda done, total, name, ok: seen.append((done, ok)))
    table = pd.read_csv(out / "comparison.csv", keep_default_na=False, na_values=[""])
    # The contract's columns first, then the per-joint truth errors (docs/compare.md).
    assert list(table.columns)[:len(COLUMNS)] == list(COLUMNS)
    extra = list(table.columns)[len(COLUMNS):]
    assert all(c.startswith(JOINT_TRUTH_PREFIX) or c == "truth_frames" for c in extra), extra
    assert len(table) == 4 * 3
    assert list(table["session"].drop_duplicates()) == ["wave_average", "corrupt", "wave_tall",
                                                        "wave_short_untruthed"]
    assert list(table["variant"][:3]) == ["galvvj", "world-frame", "ik"]
    bad = table[table["session"] == "corrupt"]
    assert all("corrupt.csv" in status and "\n" not in status for status in bad["status"])
    assert bad["mean_wbf"].isna().all()
    good = table[table["session"] != "corrupt"]
    assert (good["status"] == "ok").all()
    frames_expected = [synthesize("wave", s, noise=False, duration_scale=0.25).session.n_frames
                       for s in ("average", "tall", "short")]
    assert list(good["frames"][::3]) == frames_expected
    # Ground truth: noise-free GA-LVVJ recovers it; the session without true_J has empty cells.
    truth = good.set_index(["session", "variant"])["truth_mean_abs_error_rad"]
    assert truth["wave_average", "galvvj"] < 1e-6 and truth["wave_tall", "galvvj"] < 1e-6
    assert truth["wave_average", "ik"] > 1e-3
    assert truth[["wave_short_untruthed"]].isna().all()
    raw = (out / "comparison.csv").read_text(encoding="utf-8").splitlines()
    assert any(line.startswith("wave_short_untruthed,galvvj,") and ",,," in line for line in raw)
    # robot = target in the stand-in: GA-LVVJ's joint error is only its clamping to the limits,
    # the IK's targets differ from the human model (the elbow offset alone is 0.14 rad).
    joint = good.set_index(["session", "variant"])["max_joint_error_rad"]
    for session in ("wave_average", "wave_tall"):
        assert joint[session, "ik"] > 0.1 > joint[session, "galvvj"]
    assert set(result.failures["session"]) == {"corrupt"}
    assert result.n_failed_sessions == 1
    assert [done for done, _ in seen] == [1, 2, 3, 4]
    assert [ok for _, ok in seen] == [True, False, True, True]
    for name in ("comparison.md", "comparison_similarity.png", "comparison_truth_error.png"):
        assert (out / name).stat().st_size > 0
    markdown = (out / "comparison.md").read_text(encoding="utf-8")
    assert "## Across demonstrators" in markdown and "corrupt" in markdown
    assert "comparison_similarity.png" in markdown and "comparison_truth_error.png" in markdown
    assert not list(out.glob(".*tmp*"))


def test_comparison_markdown_is_deterministic(standin, session_files, tmp_path):
    first = compare_sessions(session_files[:2], ["galvvj"], tmp_path / "a", jobs=1)
    second = compare_sessions(session_files[:2], ["galvvj"], tmp_path / "b", jobs=1)
    text = [(r.out_dir / "comparison.md").read_text(encoding="utf-8") for r in (first, second)]
    assert text[0] == text[1]


@pytest.mark.skipif(multiprocessing.get_start_method() != "fork",
                    reason="the stand-in pipeline reaches worker processes only when forked")
def test_parallel_compare_gives_the_serial_table(standin, session_files, tmp_path):
    serial = compare_sessions(session_files, ["galvvj", "single-torso"], tmp_path / "s", jobs=1)
    parallel = compare_sessions(session_files, ["galvvj", "single-torso"], tmp_path / "p",
                                jobs=2)
    columns = [c for c in COLUMNS if c != "mapping_us_per_frame"]
    pd.testing.assert_frame_equal(serial.table[columns], parallel.table[columns])


def test_cli_exits_1_after_writing_everything_when_a_session_failed(standin, session_files,
                                                                    tmp_path):
    out = tmp_path / "cli"
    result = CliRunner().invoke(app, ["compare", *map(str, session_files), "--variants",
                                      "galvvj,single-torso", "--out", str(out), "--jobs", "1"])
    assert result.exit_code == 1, result.output
    assert "corrupt.csv" in result.stderr
    assert "Traceback" not in result.output
    assert (out / "comparison.csv").exists() and (out / "comparison.md").exists()
    ok = CliRunner().invoke(app, ["compare", str(session_files[0]), "--variants", "galvvj",
                                  "--out", str(tmp_path / "ok"), "--jobs", "1"])
    assert ok.exit_code == 0, ok.output


def test_cli_unknown_variant_is_a_one_line_error(session_files, tmp_path):
    result = CliRunner().invoke(app, ["compare", str(session_files[0]), "--variants", "nope",
                                      "--out", str(tmp_path / "x")])
    assert result.exit_code == 1
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "'nope'" in lines[0] and "single-torso" in lines[0]
    assert not (tmp_path / "x").exists()


def test_compare_with_the_real_pipeline(session_files, tmp_path):
    result = compare_sessions(session_files[:1], list(pipeline.VARIANTS), tmp_path / "real",
                              jobs=1)
    table = result.table.set_index("variant")
    assert (table["status"] == "ok").all(), table["status"].to_dict()
    truth = table["truth_mean_abs_error_rad"]
    assert truth["galvvj"] < 1e-6
    # The synthetic average body has rounded, uneven shoulders and hips ahead of the spine, so
    # one torso frame for all limbs cannot be exact (the tests above bound it in closed form).
    assert min(truth["single-torso"], truth["world-frame"], truth["ik"]) > 1e-3
    similarity = table[["mean_wbf", "mean_llf", "min_wbf", "min_llf"]].to_numpy()
    assert np.all((similarity > 0) & (similarity <= 1))
    assert np.all(table["min_wbf"] <= table["mean_wbf"])
    # Microseconds against milliseconds: each row carries its own variant's timing.
    assert table.at["ik", "mapping_us_per_frame"] > 5 * table.at["galvvj", "mapping_us_per_frame"]


def test_repeated_stems_get_distinct_labels(standin, session_files, tmp_path):
    copy = tmp_path / "again" / session_files[0].name
    copy.parent.mkdir()
    copy.write_bytes(session_files[0].read_bytes())
    result = compare_sessions([session_files[0], copy], ["galvvj"], tmp_path / "out", jobs=1)
    assert list(result.table["session"]) == ["wave_average", "wave_average#2"]
    assert (result.table["status"] == "ok").all()


def test_unknown_robot_is_one_error_before_any_session(session_files, tmp_path):
    with pytest.raises(ImitateEvalError, match="unknown robot"):
        compare_sessions(session_files, ["galvvj"], tmp_path / "out", robot="robbie", jobs=1)
    assert not (tmp_path / "out").exists()


def test_compare_can_animate_every_row(session_files, tmp_path):
    from PIL import Image

    from imitate_eval.compare import ANIMATION_DIR, animation_name

    result = compare_sessions(session_files[:1], ["galvvj", "single-torso"], tmp_path / "anim",
                              jobs=1, animate=True)
    assert (result.table["status"] == "ok").all(), result.table["status"].tolist()
    text = (tmp_path / "anim" / "comparison.md").read_text()
    for variant in ("galvvj", "single-torso"):
        name = animation_name("wave_average", variant)
        assert Image.open(tmp_path / "anim" / ANIMATION_DIR / name).n_frames > 1
        assert f"({ANIMATION_DIR}/{name})" in text
    plain = compare_sessions(session_files[:1], ["galvvj"], tmp_path / "plain", jobs=1)
    assert not (tmp_path / "plain" / ANIMATION_DIR).exists()
    assert "## Animations" not in (tmp_path / "plain" / "comparison.md").read_text()
    assert plain.table["status"].tolist() == ["ok"]


def test_the_peer_recovers_a_flat_torso_and_misreads_a_twisted_one():
    # Independent source: the angles the ideal skeleton was posed with. A torso whose shoulders
    # sit in the spine's plane, level, untwisted: the peer's one frame is GA-LVVJ's four.
    from dataclasses import replace

    from imitate_eval.peer import peer_angles
    from imitate_eval.synth import BODY_SHAPES, pose_points

    rng = np.random.default_rng(4)
    n = 400
    ranges = {"LShoulderPitch": (-1.5, 1.5), "LShoulderRoll": (0.1, 1.2),
              "LElbowYaw": (-1.5, 1.5), "LElbowRoll": (-1.4, -0.2),
              "RShoulderPitch": (-1.5, 1.5), "RShoulderRoll": (-1.2, -0.1),
              "RElbowYaw": (-1.5, 1.5), "RElbowRoll": (0.2, 1.4),
              "LHipRoll": (-0.3, 0.5), "LHipPitch": (-1.2, 0.3), "LKneePitch": (0.1, 2.0),
              "RHipRoll": (-0.5, 0.3), "RHipPitch": (-1.2, 0.3), "RKneePitch": (0.1, 2.0)}
    truth = {joint: rng.uniform(low, high, n) for joint, (low, high) in ranges.items()}
    flat = replace(BODY_SHAPES["average"], shoulder_forward_m=0.0, shoulder_tilt_m=0.0,
                   hip_forward_m=0.0)
    angles, held = peer_angles(pose_points(truth, flat))
    for joint, values in truth.items():
        np.testing.assert_allclose(angles[joint], values, atol=1e-9, err_msg=joint)
        assert not held[joint].any()
    # The upper torso turned by 0.3 rad on the lower one: the legs are read in the upper frame.
    twisted = pose_points(truth, flat, torso_twist_rad=(0.3, 0.0, 0.0))
    angles, _ = peer_angles(twisted)
    assert np.abs(angles["LHipRoll"] - truth["LHipRoll"]).max() > 0.05


def test_compare_reports_the_truth_error_of_every_joint(session_files, tmp_path):
    # The per-joint columns pool to the session's overall truth error (the mean over joints of
    # per-joint means is the mean over all joint-frames when every joint has every frame).
    result = compare_sessions(session_files[:1], ["galvvj", "peer"], tmp_path / "joints", jobs=1)
    table = result.table.set_index("variant")
    columns = [c for c in table.columns if c.startswith(JOINT_TRUTH_PREFIX)]
    assert {"truth_mean_abs_error_rad_LElbowRoll", "truth_mean_abs_error_rad_RKneePitch"} <= set(
        columns)
    for variant in ("galvvj", "peer"):
        per_joint = table.loc[variant, columns].to_numpy(dtype=float)
        assert np.mean(per_joint) == pytest.approx(table.loc[variant, "truth_mean_abs_error_rad"],
                                                   rel=1e-9)
    markdown = (tmp_path / "joints" / "comparison.md").read_text(encoding="utf-8")
    assert "## Error against ground truth per joint" in markdown
    assert "| LElbowRoll |" in markdown
