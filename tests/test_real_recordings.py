"""Real Kinect v2 recordings by others (datasets/real): what a user must be able to rely on.

Each property is checked from the run's own outputs and the raw points, recomputed here:
no NaN, no target jump of more than 1 rad in a frame where no link vector deciding it turned by
more than 0.5 rad, no mode episode shorter than the three-loop minimum, no single support or
walking in the upper-body gestures (and, in the Kinectron take, single support only where the
lifted leg's knee, ankle and foot point all rose), the centre of mass inside the support.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from imitate_eval.config import Config
from imitate_eval.ingest import read_session
from imitate_eval.pipeline import run_pipeline
from imitate_eval.robot import load_robot
from imitate_eval.skeleton import JOINT_INDEX

REAL = Path(__file__).resolve().parents[1] / "datasets" / "real"
UPPER_BODY = ("Ges01_wavehand.csv", "Ges04_comehere.csv", "joints.csv")
RECORDINGS = sorted(p for p in REAL.rglob("*") if p.suffix in (".csv", ".json"))

# The link vectors (from, to) that decide each angle of the segmented-torso mapping, per side.
_TORSO_UPPER = (("SpineMid", "SpineShoulder"), ("SpineShoulder", "Shoulder{s}"))
_TORSO_LOWER = (("SpineBase", "SpineMid"), ("SpineBase", "Hip{s}"))
_ARM = _TORSO_UPPER + (("Shoulder{s}", "Elbow{s}"),)
_LEG = _TORSO_LOWER + (("Hip{s}", "Knee{s}"),)
DECIDING = {
    "ShoulderPitch": _ARM, "ShoulderRoll": _ARM,
    "ElbowYaw": _ARM + (("Elbow{s}", "Wrist{s}"),), "ElbowRoll": _ARM + (("Elbow{s}", "Wrist{s}"),),
    "HipRoll": _LEG, "HipPitch": _LEG, "AnkleRoll": _LEG,
    "KneePitch": _LEG + (("Knee{s}", "Ankle{s}"),), "AnklePitch": _LEG + (("Knee{s}", "Ankle{s}"),),
}


@pytest.fixture(scope="module")
def runs():
    robot = load_robot("nao")
    out = {}
    for path in RECORDINGS:
        session = read_session(path)
        out[path.name] = (session, run_pipeline(session, robot))
    return out


def test_the_real_recordings_are_shipped_with_their_licences():
    assert {p.name for p in RECORDINGS} == {*UPPER_BODY, "recorded_skeleton.json"}
    for folder in ("labanotation", "kinectron"):
        # the MIT licence's grant, word for word
        assert "Permission is hereby granted, free of charge" in " ".join(
            (REAL / folder / "LICENSE.txt").read_text().split())
    readme = (REAL / "README.md").read_text()
    assert "microsoft/LabanotationSuite" in readme and "kinectron/kinectron" in readme


@pytest.mark.parametrize("name", [p.name for p in RECORDINGS])
def test_no_nan_and_the_com_inside_the_support(runs, name):
    _, result = runs[name]
    frames = result.frames
    columns = [c for c in frames if c.startswith(("target_", "robot_", "human_"))]
    assert np.isfinite(frames[columns].to_numpy(dtype=float)).all()
    assert np.isfinite(frames[["wbf", "llf"]].to_numpy(dtype=float)).all()
    assert result.summary["com_outside_support_steps"] == 0
    assert frames["com_margin_m"].min() > 0


def _link_turns_since_seen(session, a: str, b: str) -> np.ndarray:
    """(n,) angle the link a->b turned since the last earlier frame it was seen in (rad)."""
    usable = session.tracked
    v = session.points_m[:, JOINT_INDEX[b]] - session.points_m[:, JOINT_INDEX[a]]
    seen = usable[:, JOINT_INDEX[a]] & usable[:, JOINT_INDEX[b]]
    turns = np.zeros(len(v))
    last = None
    for i in range(len(v)):
        if not seen[i]:
            continue
        if last is not None:
            cos = v[i] @ v[last] / np.linalg.norm(v[i]) / np.linalg.norm(v[last])
            turns[i] = math.acos(min(1.0, max(-1.0, cos)))
        last = i
    return turns


@pytest.mark.parametrize("name", [p.name for p in RECORDINGS])
def test_no_target_jumps_without_a_fast_link(runs, name):
    session, result = runs[name]
    frames = result.frames
    # The continuity rule moves a target at most max_jump_rad a frame unless a deciding link
    # turned fast; a step of exactly that much is the rule at work (rounding puts it a few
    # ulps either side), so a jump is a step beyond it.
    limit = Config().mapping.max_jump_rad + 1e-9
    for joint, links in DECIDING.items():
        for prefix, side in (("L", "Left"), ("R", "Right")):
            target = frames[f"target_{prefix}{joint}"].to_numpy()
            jumps = np.flatnonzero(np.abs(np.diff(target)) > limit) + 1
            if not jumps.size:
                continue
            fast = np.zeros(len(target), dtype=bool)
            for a, b in links:
                fast |= _link_turns_since_seen(session, a.format(s=side), b.format(s=side)) > 0.5
            assert fast[jumps].all(), (f"{prefix}{joint}", jumps[~fast[jumps]])


def _episodes(values: np.ndarray) -> list[tuple[str, int, int]]:
    """(value, first frame, length) of each run of equal values."""
    change = np.flatnonzero(values[1:] != values[:-1]) + 1
    starts = np.concatenate([[0], change])
    ends = np.concatenate([change, [len(values)]])
    return [(str(values[s]), int(s), int(e - s)) for s, e in zip(starts, ends, strict=True)]


@pytest.mark.parametrize("name", [p.name for p in RECORDINGS])
def test_no_mode_episode_shorter_than_three_loops(runs, name):
    _, result = runs[name]
    config = Config()
    minimum = config.modes.consecutive_loops * config.loops.motion_loop_frames
    episodes = _episodes(result.frames["mode"].to_numpy())
    # the last episode may be cut short by the end of the recording
    short = [e for e in episodes[:-1] if e[2] < minimum]
    assert not short, short


@pytest.mark.parametrize("name", UPPER_BODY)
def test_upper_body_gestures_stay_in_double_support(runs, name):
    _, result = runs[name]
    assert set(result.frames["mode"]) == {"double"}
    assert result.summary["walks"] == 0


def test_kinectron_single_support_only_where_the_leg_really_rose(runs):
    session, result = runs["recorded_skeleton.json"]
    frames = result.frames
    single = frames["mode"].to_numpy() == "single"
    assert single.any()      # the left foot is lifted about 10 cm at t = 6.2 s
    assert result.summary["walks"] == 0
    up = np.asarray(result.floor.up_camera)
    height = session.points_m @ up           # (n, 25) heights along the floor's normal

    def rise(joint: str) -> np.ndarray:
        left = height[:, JOINT_INDEX[f"{joint}Left"]]
        right = height[:, JOINT_INDEX[f"{joint}Right"]]
        return left - right - np.median(left - right)   # against the standing stance

    lifted = (rise("Knee") > 0.05) & (rise("Ankle") > 0.05) & (rise("Foot") > 0.05)
    for _, start, length in [e for e in _episodes(single) if e[0] == "True"]:
        # each single-support episode follows a lift of at least three frames just before it
        window = lifted[max(0, start - 30):start + length]
        runs_of_lift = [e[2] for e in _episodes(window) if e[0] == "True"]
        assert runs_of_lift and max(runs_of_lift) >= 3, start
        assert (frames["support"].to_numpy()[start:start + length] == "right").all()


@pytest.mark.parametrize("name", [p.name for p in RECORDINGS])
def test_evaluation_starts_once_the_robot_reached_the_first_pose(runs, name):
    _, result = runs[name]
    frames = result.frames
    start = int(np.argmax(frames["evaluated"].to_numpy()))
    assert frames["evaluated"].to_numpy()[start:].all()
    arm = [c[len("robot_"):] for c in frames if c.startswith("robot_")
           and any(k in c for k in ("Shoulder", "Elbow", "Wrist", "Head"))]
    error = np.abs(frames[[f"robot_{j}" for j in arm]].to_numpy()
                   - frames[[f"target_{j}" for j in arm]].to_numpy())
    # every arm and head joint has come within 0.05 rad of its target by the start, and one
    # of them did so only then
    close = error[:start + 1] <= 0.05
    assert close.any(axis=0).all()
    assert not close[:start].any(axis=0).all()
    assert result.summary["settling_time_s"] < 1.0
