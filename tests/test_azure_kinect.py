"""Azure Kinect Body Tracking: the joint layout table, the offline_processor JSON and CSV readers.

Expected values restate the fixtures' formulas (tests/fixtures/make_fixtures.py) and the joint
correspondence as tests/recording_writers.py states it from the documentation, never the
importer's own table. The GA-LVVJ check poses an ideal Kinect v2 skeleton by known angles
(synth.pose_points), writes it as Azure Kinect would see it, and maps it back.
"""

from __future__ import annotations

import json
import random
from pathlib import Path

import numpy as np
import pytest

from hardening_helpers import import_error, invoke, one_line_error
from imitate_eval.importers import import_recording
from imitate_eval.ingest import read_session
from imitate_eval.layouts import AZURE_KINECT, KINECT_V2, LAYOUTS, SkeletonLayout, to_kinect_v2
from imitate_eval.mapping import GALVVJ_JOINTS, PER_FRAME_RULES, galvvj_angles
from imitate_eval.robot import load_robot
from imitate_eval.skeleton import JOINT_INDEX, KINECT_JOINTS
from imitate_eval.synth import pose_points
from recording_writers import (
    AZURE_JOINTS,
    AZURE_OF_KINECT,
    AZURE_ONLY,
    azure_offline_json,
    kinect_to_azure_mm,
    write_json,
)

FIXTURES = Path(__file__).resolve().parent / "fixtures"
AZURE_JSON = FIXTURES / "azure_offline.json"
AZURE_CSV = FIXTURES / "azure_bodies.csv"
K = np.array(AZURE_OF_KINECT)


def azure_kinect_m(b: int, f: int) -> np.ndarray:
    """Kinect v2 points of the fixtures' body b in frame f: Azure joint K[j] for Kinect joint j,
    millimetres to metres, x and y turned round."""
    x = -150.0 + 10 * K + 2 * f + 600 * b
    y = 300.0 - 25 * K
    z = 2000.0 + 3 * K + 500 * b
    return np.stack([-x, -y, z], axis=1) / 1000.0


# --- the layout table ---------------------------------------------------------------------------

def test_the_table_is_the_documented_correspondence():
    assert AZURE_KINECT.joints == AZURE_JOINTS
    np.testing.assert_array_equal(AZURE_KINECT.source_index, AZURE_OF_KINECT)
    unused = sorted(set(range(32)) - set(AZURE_OF_KINECT))
    assert unused == sorted(AZURE_ONLY)
    assert [AZURE_JOINTS[k] for k in unused] == ["CLAVICLE_LEFT", "CLAVICLE_RIGHT", "NOSE",
                                                 "EYE_LEFT", "EAR_LEFT", "EYE_RIGHT",
                                                 "EAR_RIGHT"]
    assert AZURE_KINECT.metres_per_unit == 0.001
    assert [int(s) for s in AZURE_KINECT.state_of_confidence] == [0, 1, 2, 2]


def test_every_layout_keeps_left_and_right():
    """A proper rotation (det +1) and names that keep their side: no layout mirrors a body."""
    for layout in LAYOUTS.values():
        assert np.isclose(np.linalg.det(np.array(layout.axes_to_kinect)), 1.0), layout.name
        for kinect, source in layout.kinect_source.items():
            for side in ("Left", "Right"):
                if side in kinect:
                    assert side.upper() in source.upper(), (layout.name, kinect, source)


def test_a_person_facing_azure_has_the_kinect_v2_left_at_minus_x():
    # Azure: x right, y down as the camera sees. A person facing it has their left shoulder on
    # the camera's right (+x) and their head above the pelvis (-y).
    azure = np.zeros((1, 32, 3))
    azure[0, :, 2] = 2000.0
    azure[0, AZURE_JOINTS.index("SHOULDER_LEFT"), 0] = 200.0
    azure[0, AZURE_JOINTS.index("SHOULDER_RIGHT"), 0] = -200.0
    azure[0, AZURE_JOINTS.index("HEAD"), 1] = -700.0
    points, _ = to_kinect_v2(AZURE_KINECT, azure)
    assert points[0, JOINT_INDEX["ShoulderLeft"], 0] == pytest.approx(-0.2)
    assert points[0, JOINT_INDEX["ShoulderRight"], 0] == pytest.approx(0.2)
    assert points[0, JOINT_INDEX["Head"], 1] == pytest.approx(0.7)


def test_a_third_layout_is_a_table():
    """A made-up tracker (15 joints, centimetres, z backwards and x left: a half turn about y)
    converts by its table alone."""
    joints = ("pelvis", "chest", "head", "l_shoulder", "l_elbow", "l_wrist", "r_shoulder",
              "r_elbow", "r_wrist", "l_hip", "l_knee", "l_ankle", "r_hip", "r_knee", "r_ankle")
    names = ("SpineBase", "SpineShoulder", "Head", "ShoulderLeft", "ElbowLeft", "WristLeft",
             "ShoulderRight", "ElbowRight", "WristRight", "HipLeft", "KneeLeft", "AnkleLeft",
             "HipRight", "KneeRight", "AnkleRight")
    layout = SkeletonLayout(name="made-up", joints=joints,
                            kinect_source=dict(zip(names, joints, strict=True)),
                            axes_to_kinect=((-1, 0, 0), (0, 1, 0), (0, 0, -1)),
                            metres_per_unit=0.01)
    rng = np.random.default_rng(3)
    source = rng.uniform(-200, 200, (4, 15, 3))
    points, state = to_kinect_v2(layout, source)
    for k, name in enumerate(names):
        x, y, z = source[:, k].T
        np.testing.assert_allclose(points[:, JOINT_INDEX[name]],
                                   np.stack([-x, y, -z], axis=1) / 100, rtol=1e-15)
    others = [JOINT_INDEX[n] for n in KINECT_JOINTS if n not in names]
    assert np.isnan(points[:, others]).all() and (state[:, others] == 0).all()
    assert (np.delete(state, others, axis=1) == 2).all()


def test_a_tilted_tracker_is_rotated():
    """Axes that are no signed permutation: the general rotation, p_kinect = R @ p."""
    c, s = np.cos(0.3), np.sin(0.3)
    rotation = ((1.0, 0.0, 0.0), (0.0, c, -s), (0.0, s, c))
    layout = SkeletonLayout(name="tilted", joints=KINECT_JOINTS,
                            kinect_source=dict(KINECT_V2.kinect_source), axes_to_kinect=rotation)
    source = np.random.default_rng(4).normal(size=(3, 25, 3))
    points, _ = to_kinect_v2(layout, source)
    np.testing.assert_allclose(points, np.einsum("ij,nkj->nki", np.array(rotation), source),
                               rtol=0, atol=1e-15)


def test_tables_that_are_not_layouts_are_refused():
    with pytest.raises(ValueError, match="not a proper rotation"):
        SkeletonLayout(name="mirror", joints=KINECT_JOINTS,
                       kinect_source=dict(KINECT_V2.kinect_source),
                       axes_to_kinect=((-1, 0, 0), (0, 1, 0), (0, 0, 1)))
    with pytest.raises(ValueError, match="unknown tracker joints"):
        SkeletonLayout(name="typo", joints=("a",), kinect_source={"Head": "b"})


# --- offline_processor JSON ---------------------------------------------------------------------

def test_offline_processor_json_values_times_and_body_choice():
    session = import_recording(AZURE_JSON)
    assert session.body_id == 7  # in all 4 frames; body 9 in 2
    np.testing.assert_array_equal(session.frame, [3, 4, 5, 7])  # frame_id
    np.testing.assert_allclose(session.time_s, [0.0, 0.033333, 0.066666, 0.133332], rtol=0,
                               atol=1e-15)
    for f in range(4):
        np.testing.assert_allclose(session.points_m[f], azure_kinect_m(0, f), rtol=0,
                                   atol=1e-15)
    assert (session.joint_state == 2).all()  # the format has no confidence
    assert (session.hand_state == 0).all() and session.floor_plane is None


@pytest.mark.parametrize("body", [9, 1])
def test_offline_processor_json_body_by_id_or_index(body):
    session = import_recording(AZURE_JSON, body=body)
    assert session.body_id == 9
    assert np.isnan(session.points_m[[0, 3]]).all() and (session.joint_state[[0, 3]] == 0).all()
    for f in (1, 2):
        np.testing.assert_allclose(session.points_m[f], azure_kinect_m(1, f), rtol=0,
                                   atol=1e-15)


def test_null_and_nan_positions_are_missing_joints(tmp_path):
    """nlohmann::json, which offline_processor writes with, turns a NaN float into null."""
    data = json.loads(AZURE_JSON.read_text())
    data["frames"][1]["bodies"][0]["joint_positions"][6] = [None, None, None]  # ELBOW_LEFT
    data["frames"][2]["bodies"][0]["joint_positions"][6][0] = float("nan")
    session = import_recording(write_json(data, tmp_path / "null.json"))
    elbow = JOINT_INDEX["ElbowLeft"]
    assert np.isnan(session.points_m[[1, 2], elbow]).any(axis=1).all()
    np.testing.assert_array_equal(session.joint_state[:, elbow], [2, 0, 0, 2])


def test_joints_follow_joint_names_in_any_order(tmp_path):
    data = json.loads(AZURE_JSON.read_text())
    order = list(range(32))
    random.Random(5).shuffle(order)
    data["joint_names"] = [data["joint_names"][k] for k in order]
    data["joint_names"][data["joint_names"].index("SPINE_NAVEL")] = "SPINE_NAVAL"  # the docs
    for frame in data["frames"]:
        for body in frame["bodies"]:
            body["joint_positions"] = [body["joint_positions"][k] for k in order]
    shuffled = import_recording(write_json(data, tmp_path / "s.json"))
    np.testing.assert_array_equal(shuffled.points_m, import_recording(AZURE_JSON).points_m)


def test_without_timestamps_fps_gives_the_times(tmp_path):
    data = json.loads(AZURE_JSON.read_text())
    for frame in data["frames"]:
        del frame["timestamp_usec"]
    path = write_json(data, tmp_path / "n.json")
    assert "no timestamps in the file (no frame has a timestamp_usec): give the recording's " \
           "frame rate with --fps" in import_error(path)
    np.testing.assert_allclose(import_recording(path, fps=30).time_s,
                               np.array([0, 1, 2, 4]) / 30, rtol=0, atol=1e-15)
    assert import_error(AZURE_JSON, fps=30).endswith(
        "--fps 30.0: the recording has its own timestamps (timestamp_usec); leave out --fps")


def _edit(path_in_body: str, value):
    def change(data):
        body = data["frames"][1]["bodies"][0]
        if path_in_body == "joint":
            body["joint_positions"][6] = value
        elif path_in_body == "coordinate":
            body["joint_positions"][6][1] = value
        else:
            body[path_in_body] = value
    return change


@pytest.mark.parametrize("change, message", [
    (_edit("joint_positions", [[0, 0, 0]] * 31),
     "frame 1, body 7: joint_positions needs 32 joints, found 31"),
    (_edit("joint", [1.0, 2.0]), "frame 1, body 7, joint ELBOW_LEFT: a position is [x, y, z], "
                                 "found (a JSON list)"),
    (_edit("coordinate", "12"), "frame 1, body 7, joint ELBOW_LEFT: y '12' is not a number"),
    (_edit("coordinate", True), "frame 1, body 7, joint ELBOW_LEFT: y True is not a number"),
    (_edit("coordinate", float("inf")), "frame 1, body 7, joint ELBOW_LEFT: y inf is not a "
                                        "finite number"),
    (_edit("coordinate", 1e300), "frame 1, body 7, joint ELBOW_LEFT: y 1e+300 is outside "
                                 "[-100000, 100000]"),
    (_edit("body_id", None), "frame 1: body_id None is not a number"),
    (_edit("body_id", 2.5), "frame 1: body_id 2.5 is not a whole number"),
    (_edit("body_id", 9), "frame 1: body_id 9 appears twice"),
    (lambda d: d["frames"][2].__setitem__("timestamp_usec", 10),
     "frame 2: time_s -0.99999 is not greater than 0.033333 of frame 1"),
    (lambda d: d["frames"][3].__setitem__("timestamp_usec", 10**15),
     "frame 3, column timestamp_usec (µs): the time jumps by 1e+09 s after frame 2"),
    (lambda d: d["frames"][2].__setitem__("timestamp_usec", -5),
     "frame 2: timestamp_usec -5 is outside [0, 9.22337e+18]"),
    (lambda d: d["frames"][3].pop("frame_id"), "frame 3: no frame_id, but frame 0 has one"),
    (lambda d: d["frames"][0].__setitem__("bodies", {}),
     "frame 0: bodies is (a JSON dict), not a JSON list"),
    (lambda d: d.__setitem__("frames", []), "an Azure Kinect recording is an object with a "
                                            "non-empty list frames; found (a JSON list)"),
    (lambda d: d.__setitem__("joint_names", d["joint_names"][:31]),
     "joint_names is (a JSON list): the 32 Azure Kinect joint names"),
    (lambda d: d["joint_names"].__setitem__(4, "COLLARBONE"),
     "joint_names: 'COLLARBONE' is not an Azure Kinect joint"),
    (lambda d: [f.__setitem__("bodies", []) for f in d["frames"]],
     "no body in any of the 4 frames"),
])
def test_malformed_offline_processor_json(tmp_path, change, message):
    data = json.loads(AZURE_JSON.read_text())
    change(data)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(data))
    assert message in import_error(path)


# --- CSV export ---------------------------------------------------------------------------------

def test_csv_rows_of_the_chosen_body_confidences_and_times():
    session = import_recording(AZURE_CSV)
    assert session.body_id == 7  # rows 1, 3, 4 against body 9's row 2
    np.testing.assert_array_equal(session.frame, [0, 1, 2])
    np.testing.assert_allclose(session.time_s, [0.0, 0.033333, 0.066666], rtol=0, atol=1e-15)
    for f in range(3):
        np.testing.assert_allclose(session.points_m[f], azure_kinect_m(0, f), rtol=0,
                                   atol=1e-15)
    state = np.full((3, 25), 2)
    state[1, JOINT_INDEX["KneeLeft"]] = 1   # KNEE_LEFT low: not observed, predicted
    state[2, JOINT_INDEX["FootRight"]] = 0  # FOOT_RIGHT none: out of range
    np.testing.assert_array_equal(session.joint_state, state)


def test_csv_body_by_id_and_rows_named_in_messages(tmp_path):
    session = import_recording(AZURE_CSV, body=9)
    assert session.body_id == 9 and session.n_frames == 1
    np.testing.assert_allclose(session.points_m[0], azure_kinect_m(1, 0), rtol=0, atol=1e-15)
    lines = AZURE_CSV.read_text().splitlines()
    fields = lines[3].split(",")  # data row 3: body 7, frame 1
    fields[2 + 4 * 6 + 1] = "abc"  # ELBOW_LEFT_Y
    lines[3] = ",".join(fields)
    path = tmp_path / "text.csv"
    path.write_text("\n".join(lines) + "\n")
    assert import_error(path).endswith("data row 3, column ELBOW_LEFT_Y: 'abc' is not a number")


def test_csv_header_spellings_and_column_order(tmp_path):
    lines = AZURE_CSV.read_text().splitlines()
    header = lines[0].split(",")
    header = [h.replace("_X", ".x").replace("_Y", ".y").lower() for h in header]
    header = [h.replace("spine_navel", "spine_naval") for h in header]
    rows = [line.split(",") for line in lines[1:]]
    order = list(range(len(header)))
    random.Random(2).shuffle(order)
    text = "\n".join(",".join(r[k] for k in order) for r in [header, *rows]) + "\n"
    path = tmp_path / "spelled.csv"
    path.write_text(text)
    spelled, plain = import_recording(path), import_recording(AZURE_CSV)
    for name in ("frame", "time_s", "points_m", "joint_state"):
        np.testing.assert_array_equal(getattr(spelled, name), getattr(plain, name))


def _csv_with(tmp_path: Path, edit) -> Path:
    lines = AZURE_CSV.read_text().splitlines()
    rows = [line.split(",") for line in lines]
    edit(rows)
    path = tmp_path / "edited.csv"
    path.write_text("\n".join(",".join(r) for r in rows) + "\n")
    return path


def _drop_columns(rows, names):
    keep = [k for k, name in enumerate(rows[0]) if name not in names]
    rows[:] = [[r[k] for k in keep] for r in rows]


@pytest.mark.parametrize("edit, message", [
    (lambda r: r[2].__setitem__(5, "4"),
     "data row 2, column PELVIS_CONFIDENCE: 4 is not an Azure Kinect confidence level"),
    (lambda r: r[2].__setitem__(5, "1.5"), "data row 2, column PELVIS_CONFIDENCE: 1.5 is not "
                                           "an integer"),
    (lambda r: r[1].__setitem__(0, "-1") or r[2].__setitem__(0, "true"),
     "data row 2, column BodyID: 'true' is not a number"),
    (lambda r: _drop_columns(r, {"ELBOW_LEFT_Y"}),
     "missing required column ELBOW_LEFT_Y (an Azure Kinect CSV names each joint's X, Y, Z)"),
    (lambda r: r[0].__setitem__(3, "PELVIS_X"), "header: column PELVIS_X appears more than once"),
    (lambda r: r[4].__setitem__(1, "4999999"), "data row 4: time_s -1e-06 is not greater"),
    (lambda r: r[3].__setitem__(2 + 4 * 3, "inf"), "data row 3, joint Neck: coordinates (-inf,"),
    (lambda r: r[3].__setitem__(2 + 4 * 3, ""), "data row 3, joint Neck: coordinates (nan,"),
    (lambda r: r[3].__setitem__(2 + 4 * 3, "1e300"),
     "data row 3, column Neck_x: -1e+297 m is beyond 100 m"),
    (lambda r: r.__delitem__(slice(1, None)), "has a header but no data rows"),
])
def test_malformed_csv(tmp_path, edit, message):
    assert message in import_error(_csv_with(tmp_path, edit))


def test_positions_in_metres_are_refused(tmp_path):
    """Some recorders convert to metres: read as the SDK's millimetres, the body would be a
    thousand times too small. The fixtures' median |coordinate| is 175 mm; in metres, 0.175."""
    data = json.loads(AZURE_JSON.read_text())
    for frame in data["frames"]:
        for body in frame["bodies"]:
            body["joint_positions"] = [[None if v is None else v / 1000 for v in p]
                                       for p in body["joint_positions"]]
    message = ("joint coordinates look like metres, not millimetres (median |value| 0.175 < "
               "20): Azure Kinect Body Tracking writes millimetres")
    assert import_error(write_json(data, tmp_path / "m.json")).endswith(message)

    def in_metres(rows):
        for row in rows[1:]:
            for k, name in enumerate(rows[0]):
                if name.endswith(("_X", "_Y", "_Z")) and row[k]:
                    row[k] = repr(float(row[k]) / 1000)
    assert import_error(_csv_with(tmp_path, in_metres)).endswith(message)


def test_csv_without_body_and_time_columns_needs_fps(tmp_path):
    path = _csv_with(tmp_path, lambda r: _drop_columns(r, {"BodyID", "Time"}) or r.pop(2))
    assert "no timestamps in the file (no time column)" in import_error(path)
    session = import_recording(path, fps=30)
    np.testing.assert_allclose(session.time_s, np.arange(3) / 30, rtol=0, atol=1e-15)
    assert session.body_id is None
    assert "--body 1: the file has no body id column" in import_error(path, body=1, fps=30)


# --- GA-LVVJ through the Azure skeleton ---------------------------------------------------------

def _posed_kinect_skeletons(n: int) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Ideal Kinect v2 skeletons posed by NAO angles drawn 0.05 rad inside NAO's limits."""
    rng = np.random.default_rng(19)
    nao = load_robot("nao")
    limits = dict(zip(nao.joint_names, zip(nao.lower_rad, nao.upper_rad, strict=True),
                      strict=True))
    truth = {name: rng.uniform(limits[name][0] + 0.05, limits[name][1] - 0.05, n)
             for name in GALVVJ_JOINTS}
    twist = rng.uniform(-0.3, 0.3, (n, 3))
    return pose_points(truth, "average", torso_twist_rad=twist), truth


def _azure_round_trip(points_m: np.ndarray, tmp_path: Path, dtype) -> np.ndarray:
    data = azure_offline_json(kinect_to_azure_mm(points_m, dtype))
    return read_session(write_json(data, tmp_path / "posed.json")).points_m


def test_galvvj_angles_are_those_of_the_kinect_v2_skeleton(tmp_path):
    """Written through the documented correspondence and axes in double precision, the Azure
    skeleton's 25 points are the Kinect ones up to the rounding of * 1000 / 1000 (1 ulp), so the
    angles agree to 1e-12 rad, and with the posed angles to the mapping's own 1e-9."""
    points, truth = _posed_kinect_skeletons(300)
    back = _azure_round_trip(points, tmp_path, np.float64)
    np.testing.assert_allclose(back, points, rtol=4e-16, atol=0)
    via_azure = galvvj_angles(back, rules=PER_FRAME_RULES)
    direct = galvvj_angles(points, rules=PER_FRAME_RULES)
    np.testing.assert_allclose(via_azure.angles_rad, direct.angles_rad, rtol=0, atol=1e-12)
    for name in GALVVJ_JOINTS:
        np.testing.assert_allclose(via_azure.angle(name), truth[name], rtol=0, atol=1e-9,
                                   err_msg=name)


def test_galvvj_angles_with_the_sdks_single_precision(tmp_path):
    """The SDK stores positions as float (k4a_float3_t): each coordinate rounds by at most
    2**-24 of itself, under 0.2 µm at the 3 m of these skeletons. A link of length L >= 0.1 m
    (the shortest GA-LVVJ uses, Neck->Head, is longer) then turns by at most 2 * 0.2e-6 / 0.1 =
    4e-6 rad, and an angle 0.05 rad from its singular pose (the draw's margin) by at most
    1 / sin(0.05) = 20 times that: 1e-4 rad bounds the difference."""
    points, _ = _posed_kinect_skeletons(300)
    back = _azure_round_trip(points, tmp_path, np.float32)
    assert np.abs(back - points).max() <= 2.0**-24 * np.abs(points).max() * 1.01
    via_azure = galvvj_angles(back, rules=PER_FRAME_RULES)
    direct = galvvj_angles(points, rules=PER_FRAME_RULES)
    np.testing.assert_allclose(via_azure.angles_rad, direct.angles_rad, rtol=0, atol=1e-4)


def test_cli_map_reads_an_azure_recording(tmp_path):
    points, _ = _posed_kinect_skeletons(60)
    path = write_json(azure_offline_json(kinect_to_azure_mm(points)), tmp_path / "take.json")
    result = invoke("map", path, "--out", tmp_path / "run")
    assert result.exit_code == 0, result.output
    assert "60 frames" in result.stdout
    one_line_error(invoke("map", path, "--out", tmp_path / "run2", "--fps", "30"),
                   "the recording has its own timestamps (timestamp_usec)")
