"""Every robot preset through GA-LVVJ on its own axes and through the whole pipeline.

The expected values are independent of the mapping's formulas: a demonstrator posed by the
robot's own joint angles through Pinocchio's forward kinematics of its URDF
(``synth.pose_robot_points``) must map back to those angles; Pinocchio's robot, posed at the
mapped angles, must point its links along the human's (LLF = 1); and the full runs must keep
the centre of mass inside the robot's own support and leave no key joint without figures.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from imitate_eval import report
from imitate_eval.cli import app
from imitate_eval.config import Config, MappingConfig
from imitate_eval.contacts import LIMIT_VIOLATION_RAD
from imitate_eval.limbs import solution_ranges
from imitate_eval.mapping import PER_FRAME_RULES, AngleRules, galvvj_angles, map_session
from imitate_eval.pipeline import angle_error, run_pipeline
from imitate_eval.robot import load_robot
from imitate_eval.robot_description import PRESETS, ROLE_INDEX
from imitate_eval.similarity import evaluate_similarity
from imitate_eval.synth import pose_robot_points, synthesize, truth_roles
from test_mapping import random_rotation, random_shape

#: Knees in the round trip are bent more than this (the mapping's max_hyperextension_rad, 0.2).
KNEE_BENT_RAD = 0.25
LIMB_LINKS = ("LUpperArm", "RUpperArm", "LLowerArm", "RLowerArm", "LThigh", "RThigh", "LTibia",
              "RTibia")


@pytest.fixture(scope="module", params=PRESETS)
def robot(request):
    return load_robot(request.param)


def random_robot_angles(robot, rng: np.random.Generator, n: int,
                        margin_rad: float = 0.05) -> np.ndarray:
    """``(n, n_joints)``: every truth role's joint uniform inside its limits (``margin_rad``
    from each end), the other joints at the initial posture. Where a pair's second joint has a
    range wider than a half-turn, only the half-turn the mapping returns
    (``limbs.solution_ranges``: beyond it the same link direction has another solution inside
    the limits, and either is right)."""
    limits = {j: (lo, hi) for j, lo, hi in zip(robot.joint_names, robot.lower_rad,
                                               robot.upper_rad, strict=True)}
    ranges = solution_ranges(robot.structure, robot.roles, limits)
    angles = np.tile(robot.initial_joint_angles(), (n, 1))
    for role in truth_roles(robot):
        k = robot.joint_index[robot.roles[role]]
        lo, hi = ranges[role]
        if role.endswith("KneePitch"):
            # Bent more than max_hyperextension_rad either way: a straighter knee may bend
            # either way, and the mapping reads which from the frame before.
            lo, hi = (max(lo, KNEE_BENT_RAD), hi) if hi > -lo else (lo, min(hi, -KNEE_BENT_RAD))
        assert hi - lo > 0.5, (role, lo, hi)
        angles[:, k] = rng.uniform(lo + margin_rad, hi - margin_rad, n)
    return angles


def robot_angle(robot, angle_set, role: str) -> np.ndarray:
    """A role's angle of ``galvvj_angles(..., robot=robot)`` in the robot's own convention."""
    sign = dict(zip(("HeadYaw", "HeadPitch"), robot.structure.head_signs, strict=True))
    return sign.get(role, 1.0) * angle_set.angles_rad[:, ROLE_INDEX[role]]


def test_round_trip_from_random_angles_inside_the_limits_is_exact(robot):
    """Posed by random angles inside the joint limits (random body, orientation, place), the
    demonstrator maps back to them to 1e-9 rad on every joint GA-LVVJ decides (HeadYaw comes
    from face tracking, not from the points)."""
    rng = np.random.default_rng(31)
    n = 1500
    truth = random_robot_angles(robot, rng, n)
    rotation = np.stack([random_rotation(rng) for _ in range(n)])
    points = pose_robot_points(robot, truth, random_shape(rng), root_rotation=rotation,
                               root_position_m=rng.uniform(-1, 1, (n, 3)))
    # Frames are independent draws: each is mapped on its own, from the initial posture (a
    # knee bent less than max_hyperextension_rad keeps the bend side of the frame before).
    parts = [galvvj_angles(points[i:i + 1], rules=PER_FRAME_RULES, robot=robot)
             for i in range(n)]
    mapped = dataclasses.replace(parts[0], angles_rad=np.vstack([p.angles_rad for p in parts]))
    roles = [r for r in truth_roles(robot) if r != "HeadYaw"]
    assert len(roles) >= 15
    for role in roles:
        k = robot.joint_index[robot.roles[role]]
        error = np.abs(angle_error(robot_angle(robot, mapped, role), truth[:, k]))
        assert error.max() < 1e-9, (role, robot.roles[role], float(error.max()))


def test_pinocchio_links_posed_at_the_mapped_angles_point_like_the_humans(robot):
    """On an ideal demonstrator (posed with NAO's angles, not the robot's), the robot posed at
    the mapped angles by Pinocchio points every limb link in its mother link's frame along the
    human's link: LLF = 1."""
    session = synthesize("experiment1", "broad", noise=False).session
    config = Config(mapping=MappingConfig(temporal_filter="none"))
    mapping = map_session(session, robot, config)
    columns = [robot.joint_names.index(name) for name in mapping.joint_names]
    angles = np.tile(robot.initial_joint_angles(), (session.n_frames, 1))
    angles[:, columns] = mapping.human_rad
    q = np.stack([robot.configuration(a) for a in angles])
    # The human mother frames by the mapping's own rules (here: no blending).
    result = evaluate_similarity(robot, q, session.points_m, AngleRules.from_config(config.mapping))
    for link in LIMB_LINKS:
        k = result.links.index(link)
        np.testing.assert_allclose(result.llf_links[:, k], 1.0, atol=1e-9, err_msg=link)


@pytest.fixture(scope="module")
def runs(robot):
    """Noise-free single-support and noisy walking runs of a demonstrator posed by the robot's
    own angles (``synth --robot``), and an exact one without the temporal rules."""
    posed_for = None if robot.name == "nao" else robot
    out = {}
    for program, noise in (("experiment1", False), ("walk", True)):
        session = synthesize(program, "average", noise=noise, robot=posed_for).session
        out[program] = (session, run_pipeline(session, robot))
    session = out["experiment1"][0]
    out["exact"] = (session, map_session(session, robot, Config(
        mapping=MappingConfig(temporal_filter="none"))))
    return out


def test_the_truth_is_posed_in_the_robots_own_joints(robot, runs):
    session, result = runs["experiment1"]
    roles = truth_roles(robot)
    assert set(session.truth_rad) == {robot.roles[r] for r in roles}
    assert result.summary["truth_robot"] == robot.name
    for k, joint in enumerate(robot.joint_names):
        if joint in session.truth_rad:
            values = session.truth_rad[joint]
            assert ((values >= robot.lower_rad[k]) & (values <= robot.upper_rad[k])).all()


def test_noise_free_truth_is_recovered_exactly_without_the_temporal_rules(robot, runs):
    session, mapping = runs["exact"]
    assert mapping.valid.all()
    for k, joint in enumerate(mapping.joint_names):
        if joint in session.truth_rad:
            error = np.abs(angle_error(mapping.target_rad[:, k], session.truth_rad[joint]))
            assert error.max() < 1e-9, (joint, float(error.max()))


@pytest.mark.parametrize("program, mode", [("experiment1", "single"), ("walk", "walking")])
def test_full_run_balances_on_the_robots_own_soles(robot, runs, program, mode):
    _, result = runs[program]
    summary = result.summary
    assert summary["robot"] == robot.name
    assert summary["frames_by_mode"].get(mode, 0) > 10
    assert summary["com_outside_support_steps"] == 0
    assert summary["min_com_margin_m"] > 0.0
    assert np.isfinite(result.frames["wbf"]).all() and np.isfinite(result.frames["llf"]).all()
    for k, joint in enumerate(robot.joint_names):
        if f"robot_{joint}" in result.frames:
            values = result.frames[f"robot_{joint}"]
            # The QP lets a joint reach JOINT_LIMIT_TOL_RAD beyond its limit, that bound itself
            # rounded: a violation is beyond it by more than rounding (contacts.py's rule).
            assert values.between(robot.lower_rad[k] - LIMIT_VIOLATION_RAD,
                                  robot.upper_rad[k] + LIMIT_VIOLATION_RAD).all()


@pytest.mark.parametrize("program", ["experiment1", "walk"])
def test_table_1_and_the_truth_table_have_every_driven_joint(robot, runs, program):
    _, result = runs[program]
    roles = report.run_roles(result.summary)
    table = report.joint_error_table(result.frames, roles)
    driven = set(result.mapping.joint_names)
    assert set(table["joint"]) == driven
    assert np.isfinite(table["mean_abs_error_rad"]).all()
    assert (table["frames_compared"] > 0).all() and (table["frames_skipped"] == 0).all()
    # The key roles come first, named by the robot's own joints.
    key = [robot.roles[r] for r in report.KEY_JOINTS if r in robot.roles]
    assert list(table["joint"][:len(key)]) == key
    assert list(table["role"][:len(key)]) == [r for r in report.KEY_JOINTS if r in robot.roles]
    truth = report.truth_error_table(result.frames, roles)
    assert set(truth["joint"]) == {robot.roles[r] for r in truth_roles(robot)}
    numbers = truth.drop(columns=["joint", "role"])
    assert np.isfinite(numbers.to_numpy(dtype=float)).all() and (truth["frames_compared"] > 0).all()


def test_the_command_line_synthesises_and_maps_for_the_robot(robot, tmp_path):
    runner = CliRunner()
    made = runner.invoke(app, ["synth", "wave", "--robot", robot.name, "--no-noise",
                               "--out", str(tmp_path / "syn")])
    assert made.exit_code == 0, made.output
    stem = "wave_average" if robot.name == "nao" else f"wave_average_{robot.name}"
    session = tmp_path / "syn" / f"{stem}.parquet"
    assert session.is_file()
    out = tmp_path / "run"
    ran = runner.invoke(app, ["map", str(session), "--robot", robot.name, "--out", str(out)])
    assert ran.exit_code == 0, ran.output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["robot"] == robot.name and summary["truth_robot"] == robot.name
    # Noise-free and posed by the robot's angles: the truth is met closely.
    assert summary["truth_mean_abs_error_rad"] < 0.02
    errors = pd.read_csv(out / "joint_errors.csv")
    assert errors["mean_abs_error_rad"].notna().all()
    assert set(errors["role"]) >= {"LShoulderPitch", "LShoulderRoll", "LElbowRoll", "LKneePitch"}
    text = (out / "report.md").read_text()
    tables = text[text.index("## Joint errors"):text.index("## Figures")]
    assert "## Error against the ground truth" in tables
    assert "n/a" not in tables      # Table 1 and the truth table: a figure on every row
    for role in ("LShoulderRoll", "LElbowRoll", "RKneePitch"):
        assert robot.roles[role] in tables


@pytest.fixture(scope="module")
def short_waves(robot, tmp_path_factory):
    """Two short noise-free waves of demonstrators of different build, posed by the robot."""
    from imitate_eval.synth import write_synthetic

    folder = tmp_path_factory.mktemp(f"waves_{robot.name}")
    posed_for = None if robot.name == "nao" else robot
    return [write_synthetic(synthesize("wave", shape, noise=False, duration_scale=0.6,
                                       robot=posed_for), folder)
            for shape in ("average", "tall")]


def test_compare_runs_on_the_robot(robot, short_waves, tmp_path):
    out = tmp_path / "cmp"
    ran = CliRunner().invoke(app, ["compare", *map(str, short_waves), "--robot", robot.name,
                                   "--variants", "galvvj,single-torso", "--jobs", "1",
                                   "--out", str(out)])
    assert ran.exit_code == 0, ran.output
    table = pd.read_csv(out / "comparison.csv")
    assert len(table) == 4 and (table["status"] == "ok").all()
    galvvj = table[table["variant"] == "galvvj"]
    # Posed by the robot's own angles: GA-LVVJ finds them (noise-free), the single torso does not
    # do better.
    assert (galvvj["truth_mean_abs_error_rad"] < 1e-3).all()
    assert f"Robot `{robot.name}`" in (out / "comparison.md").read_text()


def test_learn_runs_on_the_robots_own_joints(robot, short_waves, tmp_path):
    joints = [robot.roles["RShoulderPitch"], robot.roles["RElbowRoll"]]
    out = tmp_path / "learn"
    ran = CliRunner().invoke(app, ["learn", *map(str, short_waves), "--robot", robot.name,
                                   "--joints", ",".join(joints), "--components", "6",
                                   "--out", str(out)])
    assert ran.exit_code == 0, ran.output
    learned = pd.read_csv(out / "learned.csv")
    spans = []
    for joint in joints:
        assert (out / f"learned_{joint}.png").is_file()
        values = learned[joint].to_numpy(dtype=float)
        assert np.isfinite(values).all()
        spans.append(np.ptp(values))
    # A regression of the demonstrations: the waving arm moves as they do.
    assert max(spans) > 0.05
    assert ", ".join(joints) in (out / "learned.md").read_text()


def test_walk_moves_the_robots_base_by_the_demonstrators_step_and_turn(robot):
    from imitate_eval.config import config_from_dict

    synth = synthesize("walk", "average", noise=False,
                       robot=None if robot.name == "nao" else robot)
    dx_true, dy_true = synth.events["displacement_m"]
    # thresholds below the program's movements (as tests/test_pipeline.py's NAO walk)
    config = config_from_dict({"modes": {"d0_m": 0.05, "omega0_rad": 0.1}})
    result = run_pipeline(synth.session, robot, config)
    assert result.summary["com_outside_support_steps"] == 0
    end = result.frames.iloc[-1]
    assert np.hypot(end["base_x"] - dx_true, end["base_y"] - dy_true) <= 0.06
    assert abs(end["base_yaw"] - synth.events["turn_rad"]) <= 0.11


def test_a_urdf_the_mapping_cannot_place_is_one_line_naming_the_missing_roles(tmp_path):
    """Talos's URDF on its own (no description): its joints carry no Aldebaran names."""
    from imitate_eval.synth import write_synthetic

    talos = load_robot("talos")
    session = write_synthetic(synthesize("wave", noise=False, duration_scale=0.3), tmp_path)
    ran = CliRunner().invoke(app, ["map", str(session), "--robot", str(talos.urdf_path),
                                   "--out", str(tmp_path / "run")])
    assert ran.exit_code == 1
    assert ran.output.count("\n") == 1, ran.output
    assert "LShoulderPitch" in ran.output and "docs/robots.md" in ran.output
    assert not (tmp_path / "run").exists()


def test_posing_by_pinocchio_on_nao_is_the_analytic_nao_posing():
    """``pose_robot_points`` (Pinocchio's forward kinematics of NAO's URDF) and ``pose_points``
    (NAO's joint chains written out, synth.py) put every point the mapping reads at the same
    place (head yaw 0: the Kinect's Head point does not follow a yaw; the thumbs sit beside the
    palm by each one's own convention)."""
    from imitate_eval.skeleton import JOINT_INDEX
    from imitate_eval.synth import pose_points

    nao = load_robot("nao")
    rng = np.random.default_rng(5)
    n = 300
    angles = random_robot_angles(nao, rng, n)
    named = {role: angles[:, nao.joint_index[nao.roles[role]]] for role in truth_roles(nao)}
    named["HeadYaw"] = np.zeros(n)
    rotation = np.stack([random_rotation(rng) for _ in range(n)])
    by_pinocchio = pose_robot_points(nao, angles, "broad", root_rotation=rotation)
    by_formula = pose_points(named, "broad", root_rotation=rotation)
    keep = [k for name, k in JOINT_INDEX.items() if not name.startswith("Thumb")]
    np.testing.assert_allclose(by_pinocchio[:, keep], by_formula[:, keep], atol=1e-12, rtol=0)
