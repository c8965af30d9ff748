"""Importers (NTU .skeleton, KinectReader CSV, Kinectron JSON) and the `import` command.

Fixture values restate the formulas of tests/fixtures/make_fixtures.py; the real recordings are
read from ../shared/datasets next to the repository, when it is there.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from imitate_eval.cli import app
from imitate_eval.errors import ImportFormatError, SessionInputError
from imitate_eval.importers import import_recording
from imitate_eval.ingest import read_session, write_session
from imitate_eval.skeleton import JOINT_INDEX

FIXTURES = Path(__file__).resolve().parent / "fixtures"
NTU = FIXTURES / "ntu_two_bodies.skeleton"
KINECTREADER = FIXTURES / "kinectreader_small.csv"
KINECTRON = FIXTURES / "kinectron_small.json"
ID_A, ID_B = 72057594037931101, 72057594037931102
X_ID, Y_ID = 72057594037928243, 72057594037928250

SHARED = Path(__file__).resolve().parents[2] / "shared"
REAL = SHARED / "datasets" / "kinect-v2"
needs_real = pytest.mark.skipif(not REAL.is_dir(),
                                reason=f"real Kinect v2 samples not found at {REAL}")
J = np.arange(25)


def import_error(path: Path, body: int | None = None) -> str:
    with pytest.raises(ImportFormatError) as info:
        import_recording(path, body=body)
    message = str(info.value)
    assert "\n" not in message and message.startswith(str(path)), message
    return message


# --- NTU RGB+D .skeleton ----------------------------------------------------------------------

def ntu_points(b: int, f: int) -> np.ndarray:
    return np.stack([0.02 * J - 0.25 + 0.8 * b, 0.5 - 0.04 * J + 0.01 * f,
                     2.5 + b + 0.001 * J], axis=1)


def test_ntu_picks_the_body_with_most_tracked_joints():
    # A (listed second in frame 1) has 71 tracked joints, B (listed first) 15.
    session = import_recording(NTU)
    assert session.body_id == ID_A
    np.testing.assert_array_equal(session.frame, np.arange(5))  # one row per file frame
    np.testing.assert_allclose(session.time_s, np.arange(5) / 30, rtol=0, atol=1e-15)
    for f in (1, 2, 3):
        np.testing.assert_allclose(session.points_m[f], ntu_points(0, f), atol=1e-9)
    for f in (0, 4):  # A absent: missing joints, hands not tracked
        assert np.isnan(session.points_m[f]).all() and (session.joint_state[f] == 0).all()
        np.testing.assert_array_equal(session.hand_state[f], [1, 1])
    np.testing.assert_array_equal(session.hand_state[1:4], [[2, 3], [3, 2], [4, 1]])
    tip_left, tip_right = JOINT_INDEX["HandTipLeft"], JOINT_INDEX["HandTipRight"]
    np.testing.assert_array_equal(session.joint_state[1:4, tip_left], [1, 1, 1])
    np.testing.assert_array_equal(session.joint_state[1:4, tip_right], [2, 0, 2])
    others = np.delete(np.arange(25), [tip_left, tip_right])
    assert (session.joint_state[1:4][:, others] == 2).all()


@pytest.mark.parametrize("body", [0, ID_B])
def test_ntu_body_by_index_or_id(body):
    session = import_recording(NTU, body=body)
    assert session.body_id == ID_B
    for f in (0, 1, 2):
        np.testing.assert_allclose(session.points_m[f], ntu_points(1, f), atol=1e-9)
    assert np.isnan(session.points_m[3:]).all()
    np.testing.assert_array_equal(session.joint_state[0], [2] * 5 + [1] * 20)
    np.testing.assert_array_equal(session.hand_state[:3], [[0, 0]] * 3)


def test_ntu_index_one_is_the_second_body():
    assert import_recording(NTU, body=1).body_id == ID_A


def test_ntu_unknown_body_lists_the_bodies():
    assert import_error(NTU, body=7).endswith(
        f"--body 7: no body with that bodyID or index (bodies: {ID_B}, {ID_A}; indices 0..1)")


def ntu_lines() -> list[str]:
    return NTU.read_text().splitlines()


def test_ntu_truncated(tmp_path):
    path = tmp_path / "cut.skeleton"
    path.write_text("\n".join(ntu_lines()[:40]) + "\n")
    assert "the file ends at line 40 inside a body of frame 1" in import_error(path)


def test_ntu_short_joint_line(tmp_path):
    lines = ntu_lines()
    lines[10] = " ".join(lines[10].split()[:11])  # line 11: a joint of B in frame 0
    path = tmp_path / "short.skeleton"
    path.write_text("\n".join(lines) + "\n")
    assert import_error(path).endswith("line 11: a joint line needs 12 values, found 11")


# Line 3 is the first body line (bodyID, clippedEdges, then each hand's confidence and state,
# NTU RGB+D's skeleton format: its sixth value is handRightState); line 11 a joint line.
@pytest.mark.parametrize(("line", "field", "text", "message"), [
    (10, 2, "z?", "line 11: value 3 of the joint line, 'z?', is not a number"),
    (2, 5, "open", "line 3: handRightState 'open' is not a number"),
])
def test_ntu_non_numeric_value(tmp_path, line, field, text, message):
    lines = ntu_lines()
    fields = lines[line].split()
    fields[field] = text
    lines[line] = " ".join(fields)
    path = tmp_path / "text.skeleton"
    path.write_text("\n".join(lines) + "\n")
    assert import_error(path).endswith(message)


def test_ntu_extra_lines_and_bad_counts(tmp_path):
    path = tmp_path / "extra.skeleton"
    path.write_text(NTU.read_text() + "1\n")
    assert "more lines after the last of the 5 frames" in import_error(path)
    lines = ntu_lines()
    lines[1] = "one"
    path.write_text("\n".join(lines) + "\n")
    assert import_error(path).endswith(
        "line 2: expected the number of bodies of frame 0 (one whole number), found 'one'")


def test_ntu_tracked_joint_at_infinity(tmp_path):
    lines = ntu_lines()
    row = lines.index(f"{ID_A} 0 1 2 1 3 0 -0.0213 0.0512 2") + 2  # A's SpineBase, frame 1
    fields = lines[row].split()
    fields[0] = "inf"
    lines[row] = " ".join(fields)
    path = tmp_path / "inf.skeleton"
    path.write_text("\n".join(lines) + "\n")
    assert "frame 1, joint SpineBase: coordinates (inf," in import_error(path)


# --- KinectReader CSV -------------------------------------------------------------------------

def test_kinectreader_values_times_and_states():
    session = import_recording(KINECTREADER)
    np.testing.assert_array_equal(session.frame, [0, 1, 2, 3])
    # ticks of 100 ns from the first frame: 0, 333333, 666667, 1333334
    np.testing.assert_allclose(session.time_s, [0.0, 0.0333333, 0.0666667, 0.1333334],
                               rtol=0, atol=1e-12)
    for f in range(4):
        expected = np.stack([0.01 * J - 0.12 + 0.001 * f, 0.4 - 0.05 * J, 2.6 + 0.002 * J], 1)
        np.testing.assert_allclose(session.points_m[f], expected, atol=1e-12)
    state = np.full((4, 25), 2)
    state[1, JOINT_INDEX["HandLeft"]] = 1
    state[3, JOINT_INDEX["FootRight"]] = 0
    np.testing.assert_array_equal(session.joint_state, state)
    assert (session.hand_state == 0).all() and session.body_id is None


def test_kinectreader_is_recognised_by_read_session():
    from_read = read_session(KINECTREADER)
    np.testing.assert_array_equal(from_read.points_m, import_recording(KINECTREADER).points_m)


def test_kinectreader_has_one_body(tmp_path):
    assert import_recording(KINECTREADER, body=0).n_frames == 4
    assert "--body 1: a KinectReader recording holds one body" in import_error(KINECTREADER, 1)


def kinectreader_lines() -> list[str]:
    return KINECTREADER.read_bytes().decode().split("\r\n")[:-1]


def test_kinectreader_wrong_field_count(tmp_path):
    lines = kinectreader_lines()
    lines[2] = lines[2].rstrip(",").rsplit(",", 1)[0] + ","  # line 3 loses its last field
    path = tmp_path / "short.csv"
    path.write_text("\r\n".join(lines) + "\r\n")
    assert "line 3: field 101 (ThumbRight trackingState) is empty or missing" in \
        import_error(path)
    lines = kinectreader_lines()
    lines[1] += "7,"
    path.write_text("\r\n".join(lines) + "\r\n")
    assert "line 2: 102 fields, expected 101 and a trailing comma" in import_error(path)


def test_kinectreader_timestamps_must_increase(tmp_path):
    lines = kinectreader_lines()
    lines[2], lines[3] = lines[3], lines[2]
    path = tmp_path / "order.csv"
    path.write_text("\r\n".join(lines) + "\r\n")
    # line 3 now holds frame 3 (start + 1333334 ticks), line 4 frame 2 (start + 666667)
    assert import_error(path).endswith(
        "line 4: timestamp 89810960276 is not after 89811626943 of line 3")


def test_kinectreader_non_numeric_coordinate(tmp_path):
    lines = kinectreader_lines()
    fields = lines[1].split(",")
    fields[1 + 4 * JOINT_INDEX["ElbowLeft"] + 1] = "n/a!"
    lines[1] = ",".join(fields)
    path = tmp_path / "text.csv"
    path.write_text("\r\n".join(lines) + "\r\n")
    assert import_error(path).endswith("line 2, column ElbowLeft_y: 'n/a!' is not a number")


def test_a_session_csv_is_not_imported(tmp_path):
    path = tmp_path / "session.csv"
    write_session(import_recording(KINECTREADER), path)
    assert "a session CSV in the wide format needs no import" in import_error(path)


# --- Kinectron JSON ---------------------------------------------------------------------------

def kinectron_points(k: int) -> np.ndarray:
    return np.stack([-0.2 + 0.015 * J + 0.001 * k, 0.45 - 0.045 * J, 2.2 + 0.003 * J], axis=1)


def test_kinectron_values_times_hands_and_body_choice():
    session = import_recording(KINECTRON)
    assert session.body_id == X_ID  # 74 joints with coordinates against Y's 20
    np.testing.assert_array_equal(session.frame, [0, 2, 4])
    np.testing.assert_allclose(session.time_s, [0.0, 0.033, 0.066], rtol=0, atol=1e-15)
    foot = JOINT_INDEX["FootLeft"]
    for row, k in enumerate((0, 2, 4)):
        expected = kinectron_points(k)
        if k == 2:
            expected[foot] = np.nan
        np.testing.assert_allclose(session.points_m[row], expected, atol=1e-12)
    assert session.joint_state[1, foot] == 0
    assert (np.delete(session.joint_state, foot, axis=1) == 2).all()
    np.testing.assert_array_equal(session.hand_state, [[2, 3], [3, 2], [4, 0]])


@pytest.mark.parametrize("body", [1, Y_ID])
def test_kinectron_body_by_index_or_id(body):
    session = import_recording(KINECTRON, body=body)
    assert session.body_id == Y_ID
    np.testing.assert_array_equal(session.frame, [1, 5])
    np.testing.assert_allclose(session.time_s, [0.0, 0.040], rtol=0, atol=1e-15)
    assert (session.joint_state[:, :10] == 2).all() and (session.joint_state[:, 10:] == 0).all()


def test_kinectron_untracked_records_are_no_body():
    # The record with "tracked": false (trackingId 0) is neither a third body nor index 2.
    assert "(bodies: 72057594037928243, 72057594037928250; indices 0..1)" in \
        import_error(KINECTRON, body=2)


def test_kinectron_bad_json_and_bad_records(tmp_path):
    path = tmp_path / "broken.json"
    path.write_text('[{"joints": [}]')
    assert "not valid JSON: Expecting value (line 1, column 14)" in import_error(path)
    records = json.loads(KINECTRON.read_text())
    del records[2]["joints"][3]
    path.write_text(json.dumps(records))
    assert import_error(path).endswith(
        "frame 2: a body record needs 25 joints (or ExerciseCheck's 20), found 24")
    records = json.loads(KINECTRON.read_text())
    del records[4]["joints"][6]["cameraY"]
    path.write_text(json.dumps(records))
    assert import_error(path).endswith("frame 4, joint WristLeft: no cameraY")
    records = json.loads(KINECTRON.read_text())
    records[4]["record_timestamp"] = 44
    path.write_text(json.dumps(records))
    assert "frame 4: time_s 0.033 is not greater than 0.033 of frame 2" in import_error(path)


def test_unsupported_and_empty_recordings(tmp_path):
    path = tmp_path / "rec.bvh"
    path.write_text("HIERARCHY\n")
    assert "unsupported recording type '.bvh'" in import_error(path)
    path = tmp_path / "empty.json"
    path.write_text("")
    assert import_error(path).endswith("file is empty")


# --- round trip and dispatch ------------------------------------------------------------------

@pytest.mark.parametrize("source", [NTU, KINECTREADER, KINECTRON])
def test_imported_session_round_trips_and_map_reads_it_directly(tmp_path, source):
    imported = import_recording(source)
    direct = read_session(source)
    back = read_session(write_session(imported, tmp_path / "s.parquet"))
    for other in (direct, back):
        for name in ("frame", "time_s", "points_m", "joint_state", "hand_state"):
            np.testing.assert_array_equal(getattr(imported, name), getattr(other, name))
        assert other.body_id == imported.body_id


def test_import_errors_are_session_input_errors():
    assert issubclass(ImportFormatError, SessionInputError)


# --- the real recordings ----------------------------------------------------------------------

def shoulder_width_m(session) -> float:
    left = session.points_m[:, JOINT_INDEX["ShoulderLeft"]]
    right = session.points_m[:, JOINT_INDEX["ShoulderRight"]]
    return float(np.nanmedian(np.linalg.norm(left - right, axis=1)))


def check_plausible_body(session) -> None:
    present = session.joint_state > 0
    assert np.isfinite(session.points_m[present]).all()
    assert 0.25 <= shoulder_width_m(session) <= 0.5
    # Camera space: +x to the sensor's left, so a person facing it has their left side at -x.
    x = session.points_m[..., 0]
    assert np.median(x[:, JOINT_INDEX["ShoulderLeft"]] - x[:, JOINT_INDEX["ShoulderRight"]]) < 0
    y = session.points_m[..., 1]
    assert np.median(y[:, JOINT_INDEX["Head"]] - y[:, JOINT_INDEX["SpineBase"]]) > 0.4


@needs_real
@pytest.mark.parametrize("name", ["Ges01_wavehand.csv", "Ges04_comehere.csv", "joints.csv"])
def test_real_kinectreader_recordings(name):
    path = REAL / "labanotation" / name
    lines = [line for line in path.read_text().splitlines() if line.strip()]
    session = read_session(path)
    assert session.n_frames == len(lines)  # one frame per line
    ticks = np.array([int(line.split(",")[0]) for line in lines])
    np.testing.assert_allclose(session.time_s, (ticks - ticks[0]) * 1e-7, rtol=0, atol=1e-12)
    assert 0.030 < np.median(np.diff(session.time_s)) < 0.037  # about 30 fps
    first = [float(v) for v in lines[0].split(",")[1:4]]
    np.testing.assert_array_equal(session.points_m[0, JOINT_INDEX["SpineBase"]], first)
    check_plausible_body(session)


@needs_real
def test_real_kinectreader_close_range_capture_has_inferred_joints():
    session = read_session(REAL / "labanotation" / "joints.csv")
    assert 0.25 < session.inferred.mean() < 0.4  # "about a third of the joints inferred"


@needs_real
def test_real_kinectron_recording():
    path = REAL / "kinectron" / "recorded_skeleton.json"
    session = read_session(path)
    records = json.loads(path.read_text())
    assert session.n_frames == 286
    assert session.body_id == int(records[0]["trackingId"])
    stamps = np.array([r["record_timestamp"] for r in records], dtype=float)
    np.testing.assert_allclose(session.time_s, (stamps - stamps[0]) / 1000, rtol=0, atol=1e-12)
    assert {2, 3, 4} <= set(np.unique(session.hand_state).tolist())  # open, closed, lasso
    elbow = records[100]["joints"][JOINT_INDEX["ElbowRight"]]
    np.testing.assert_array_equal(session.points_m[100, JOINT_INDEX["ElbowRight"]],
                                  [elbow["cameraX"], elbow["cameraY"], elbow["cameraZ"]])
    check_plausible_body(session)


# --- the command line -------------------------------------------------------------------------

def test_cli_import_writes_the_session(tmp_path):
    out = tmp_path / "ntu.parquet"
    result = CliRunner().invoke(app, ["import", str(NTU), "--out", str(out), "--body", "0"])
    assert result.exit_code == 0, result.output
    assert result.stdout.strip() == f"wrote {out} (5 frames)"
    assert read_session(out).body_id == ID_B


def test_cli_import_bad_file_exits_1_with_one_line_and_no_output(tmp_path):
    bad = tmp_path / "bad.skeleton"
    bad.write_text("3\n1\n")
    out = tmp_path / "out.csv"
    result = CliRunner().invoke(app, ["import", str(bad), "--out", str(out)])
    assert result.exit_code == 1
    assert result.stdout == ""
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in result.stderr
    assert lines[0] == f"imitate-eval: {bad}: the file ends at line 2 inside frame 0"
    assert list(tmp_path.iterdir()) == [bad]


# --- speed ------------------------------------------------------------------------------------

@pytest.mark.slow
def test_100k_ntu_frames_import_in_seconds(tmp_path):
    lines = ntu_lines()
    body = lines[lines.index(f"{ID_A} 0 1 2 1 3 0 -0.0213 0.0512 2"):][:27]
    n = 100_000
    path = tmp_path / "long.skeleton"
    path.write_text(f"{n}\n" + ("1\n" + "\n".join(body) + "\n") * n)
    start = time.perf_counter()
    session = import_recording(path)
    elapsed = time.perf_counter() - start
    assert session.n_frames == n and session.body_id == ID_A
    assert elapsed < 20.0, f"{elapsed:.1f} s"


@pytest.mark.slow
def test_100k_kinectreader_frames_import_in_seconds(tmp_path):
    line = kinectreader_lines()[0].split(",", 1)[1]
    path = tmp_path / "long.csv"
    path.write_text("".join(f"{89810293609 + 333333 * i},{line}\n" for i in range(100_000)))
    start = time.perf_counter()
    assert import_recording(path).n_frames == 100_000
    assert time.perf_counter() - start < 10.0

