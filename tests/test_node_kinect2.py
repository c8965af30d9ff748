"""node-kinect2 body frames and ExerciseCheck body records (importers.read_node_kinect2).

The fixture's values restate the formulas of tests/fixtures/make_fixtures.py; the wrappers and
ExerciseCheck's 20-joint records are built here from the fixture as the apps store them
(ExerciseCheck: ``anchor/server/web/public/scripts/userexercise/session.js``, which drops joints
20..24 and deflates the frames with pako).
"""

from __future__ import annotations

import dataclasses
import json
import math
import zlib
from pathlib import Path

import numpy as np
import pytest

from hardening_helpers import WAVE, import_error, invoke, one_line_error
from imitate_eval.importers import import_recording
from imitate_eval.ingest import read_session
from imitate_eval.mapping import map_session
from imitate_eval.robot import load_robot
from imitate_eval.skeleton import JOINT_INDEX
from imitate_eval.synth import synthesize
from recording_writers import node_kinect2_frames, write_json

FIXTURE = Path(__file__).resolve().parent / "fixtures" / "node_kinect2_frames.json"
P_ID, Q_ID = 72057594037930001, 72057594037930002
J = np.arange(25)


def frames() -> list[dict]:
    return json.loads(FIXTURE.read_text())


def points(b: int, f: int) -> np.ndarray:
    return np.stack([0.01 * J - 0.2 + 0.5 * b + 0.002 * f, 0.6 - 0.05 * J,
                     2.4 + 0.004 * J + 0.3 * b], axis=1)


def test_body_frames_one_row_per_frame_with_the_most_tracked_body():
    session = import_recording(FIXTURE, fps=30)
    assert session.body_id == P_ID  # 100 joints with coordinates against Q's 26
    np.testing.assert_array_equal(session.frame, np.arange(5))
    np.testing.assert_allclose(session.time_s, np.arange(5) / 30, rtol=0, atol=1e-15)
    for f in range(4):
        np.testing.assert_allclose(session.points_m[f], points(0, f), rtol=0, atol=1e-12)
        np.testing.assert_array_equal(session.hand_state[f], [2 + f % 3, 4 - f % 3])
    assert (session.joint_state[:4] == 2).all()
    # frame 4: no tracked body; the row stays, empty, hands not tracked
    assert np.isnan(session.points_m[4]).all() and (session.joint_state[4] == 0).all()
    np.testing.assert_array_equal(session.hand_state[4], [1, 1])


def test_floor_clip_plane_becomes_the_floor_columns():
    plane = import_recording(FIXTURE, fps=30).floor_plane
    expected = [0.0, math.cos(0.2), math.sin(0.2), 0.8]
    for f in (0, 1, 2, 4):
        np.testing.assert_allclose(plane[f], expected, rtol=0, atol=1e-12)
    assert np.isnan(plane[3]).all()  # that frame had no floorClipPlane


@pytest.mark.parametrize("body", [1, Q_ID])
def test_body_by_index_or_tracking_id(body):
    session = import_recording(FIXTURE, body=body, fps=30)
    assert session.body_id == Q_ID
    for f in (1, 2):
        expected = points(1, f)
        expected[13:] = np.nan
        np.testing.assert_allclose(session.points_m[f], expected, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(session.joint_state[f], [2] * 13 + [0] * 12)
    for f in (0, 3, 4):
        assert np.isnan(session.points_m[f]).all()
        np.testing.assert_array_equal(session.hand_state[f], [1, 1])
    np.testing.assert_array_equal(session.hand_state[1:3], [[1, 1], [1, 1]])


def test_no_timestamps_need_fps(tmp_path):
    message = import_error(FIXTURE)
    assert message.endswith("no timestamps in the file (node-kinect2 body frames and "
                            "ExerciseCheck records store none): give the recording's frame rate "
                            "with --fps (a Kinect streams 30 frames/s)")
    np.testing.assert_allclose(import_recording(FIXTURE, fps=15).time_s, np.arange(5) / 15,
                               rtol=0, atol=1e-15)


def test_frame_timestamps_are_milliseconds_and_exclude_fps(tmp_path):
    data = frames()
    for f, frame in enumerate(data):
        frame["timestamp"] = 1_700_000_000_000 + 40 * f  # Date.now() values
    path = write_json(data, tmp_path / "t.json")
    np.testing.assert_allclose(import_recording(path).time_s, 0.04 * np.arange(5), rtol=0,
                               atol=1e-12)
    assert import_error(path, fps=30).endswith(
        "--fps 30.0: the recording has its own timestamps (timestamp, ms); leave out --fps")
    del data[2]["timestamp"]
    path = write_json(data, tmp_path / "t.json")
    assert import_error(path).endswith("frame 2: the body frame has no record_timestamp or "
                                       "timestamp, but that of frame 0 has")


def _deflated(text: str) -> str:
    """pako.deflate(text, {to: 'string'}): the zlib stream, one character per byte."""
    return zlib.compress(text.encode()).decode("latin-1")


@pytest.mark.parametrize("wrap", [
    lambda fs: {"bodyFrames": fs},
    lambda fs: [{"userId": "u1", "exerciseId": "e1", "bodyFrames": fs, "refTime": 9}],
    lambda fs: {"bodyFrames": json.dumps(fs)},
    lambda fs: {"bodyFrames": _deflated(json.dumps(fs)), "numSets": 1},
], ids=["object", "trial-in-a-list", "json-text", "deflated"])
def test_wrapped_frames_read_as_the_plain_list(tmp_path, wrap):
    path = write_json(wrap(frames()), tmp_path / "w.json")
    wrapped, plain = import_recording(path, fps=30), import_recording(FIXTURE, fps=30)
    for name in ("frame", "time_s", "points_m", "joint_state", "hand_state", "floor_plane"):
        np.testing.assert_array_equal(getattr(wrapped, name), getattr(plain, name))
    assert wrapped.body_id == plain.body_id


def test_a_deflated_string_too_large_is_refused(tmp_path, monkeypatch):
    import imitate_eval.importers as importers

    monkeypatch.setattr(importers, "INFLATE_LIMIT_BYTES", 1000)
    path = write_json({"bodyFrames": _deflated(json.dumps(frames()))}, tmp_path / "w.json")
    assert import_error(path, fps=30).endswith(
        "bodyFrames: the deflated frames inflate beyond 0 MiB")
    path = write_json({"bodyFrames": "\u4e00 not deflated"}, tmp_path / "w.json")
    assert import_error(path, fps=30).endswith(
        "bodyFrames: a string that is neither JSON nor deflated JSON")


def exercisecheck_records() -> list[dict]:
    """The fixture's body P as ExerciseCheck stores it: one tracked body record per frame,
    ``body.joints.splice(20, 5)`` applied."""
    records = []
    for frame in frames()[:4]:
        record = next(b for b in frame["bodies"] if b.get("trackingId") == str(P_ID))
        record["joints"] = record["joints"][:20]
        records.append(record)
    return records


def test_exercisecheck_records_of_20_joints(tmp_path):
    path = write_json(exercisecheck_records(), tmp_path / "ec.json")
    session = import_recording(path, fps=30)
    assert session.body_id == P_ID
    np.testing.assert_array_equal(session.frame, np.arange(4))
    for f in range(4):
        np.testing.assert_allclose(session.points_m[f, :20], points(0, f)[:20], rtol=0,
                                   atol=1e-12)
    dropped = [JOINT_INDEX[name] for name in ("HandTipLeft", "ThumbLeft", "HandTipRight",
                                              "ThumbRight")]
    assert np.isnan(session.points_m[:, dropped]).all()
    assert (session.joint_state[:, dropped] == 0).all()
    # SpineShoulder = 0.59 Neck + 0.57 SpineMid - 0.16 SpineBase (docs/session-format.md), and
    # the fixture's points are affine in the joint number J (Neck 2, SpineMid 1, SpineBase 0):
    # the estimate is the fixture's formula at J = 0.59 * 2 + 0.57 * 1 = 1.75, inferred.
    ss = JOINT_INDEX["SpineShoulder"]
    for f in range(4):
        x, y, z = 0.01 * 1.75 - 0.2 + 0.002 * f, 0.6 - 0.05 * 1.75, 2.4 + 0.004 * 1.75
        np.testing.assert_allclose(session.points_m[f, ss], [x, y, z], rtol=0, atol=1e-12)
    assert (session.joint_state[:, ss] == 1).all()
    assert (np.delete(session.joint_state, dropped + [ss], axis=1) == 2).all()


def test_large_tracking_ids_stay_exact(tmp_path):
    data = frames()
    for frame in data:
        for body in frame["bodies"]:
            if body.get("trackingId") == str(P_ID):
                body["trackingId"] = str(2**53 + 1)  # a float would make it 2**53
    session = import_recording(write_json(data, tmp_path / "id.json"), fps=30)
    assert session.body_id == 2**53 + 1


@pytest.mark.parametrize("change, message", [
    (lambda d: d[2]["bodies"].__setitem__(0, dict(d[2]["bodies"][1])),
     "frame 2: trackingId 72057594037930001 appears twice"),
    (lambda d: d.__setitem__(3, d[3]["bodies"][1]),
     "frame 3: a body record where frame 0 is a body frame; a recording holds one kind"),
    (lambda d: d[1].__setitem__("bodies", {"0": {}}),
     "frame 1: bodies is (a JSON dict), not a JSON list of body slots"),
    (lambda d: d[0].__setitem__("floorClipPlane", {"x": 0, "y": 1, "z": 0}),
     "frame 0: floorClipPlane has no w"),
    (lambda d: d[0]["floorClipPlane"].__setitem__("w", "0.8"),
     "frame 0: floorClipPlane.w '0.8' is not a number"),
    (lambda d: d[0]["floorClipPlane"].__setitem__("y", 3.0),
     "frame 0, columns floor_x, floor_y, floor_z, floor_w: (0.0, 3.0,"),
    (lambda d: d[1]["bodies"][1].__setitem__("leftHandState", 9),
     "frame 1: leftHandState 9 is outside [0, 4]"),
    (lambda d: d[1]["bodies"][1]["joints"][5].__setitem__("cameraZ", float("inf")),
     "frame 1, joint ElbowLeft: cameraZ inf is not a finite number"),
])
def test_malformed_body_frames(tmp_path, change, message):
    data = frames()
    change(data)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(data))
    assert message in import_error(path, fps=30)


@pytest.mark.parametrize("document, message", [
    ([], "holds no frames (an empty list)"),
    ({"bodyFrames": []}, "holds no frames (an empty list)"),
    ({"userId": "u1", "sets": []}, "a JSON object of none of the layouts read here (tried: "
                                    "node-kinect2 frames under bodyFrames or a body frame with "
                                    "bodies, Azure Kinect frames under frames); its keys: "
                                    "'userId, sets'"),
    ({"bodyFrames": 7}, "a JSON int: a node-kinect2 or Kinectron recording is a list of "
                        "frames or body records, or an object with bodyFrames"),
    ([3], "frame 0: a body record is a JSON object, found int"),
    ([{"bodyFrames": []}, {"bodyFrames": []}], "frame 0: a trial (with bodyFrames): a file holds "
                                               "one trial; its keys: 'bodyFrames'"),
    ([{"userId": "u1", "date": 3}], "frame 0: neither a body frame (with bodies) nor a body "
                                    "record (with joints); its keys: 'userId, date'"),
])
def test_documents_that_hold_no_frames(tmp_path, document, message):
    path = write_json(document, tmp_path / "d.json")
    assert import_error(path, fps=30).endswith(message)


def test_a_single_body_frame_is_a_recording_of_one_frame(tmp_path):
    path = write_json(frames()[0], tmp_path / "one.json")
    session = import_recording(path, fps=30)
    assert session.n_frames == 1 and session.body_id == P_ID


# --- a real skeleton through the format ---------------------------------------------------------

def test_map_reads_body_frames_as_the_session_they_were_written_from(tmp_path):
    """A shipped session written as node-kinect2 body frames maps to the same targets (the
    format has no face tracking: the session's face angles are left out of both)."""
    session = dataclasses.replace(read_session(WAVE), face_angles_rad=None)
    path = write_json(node_kinect2_frames(session), tmp_path / "wave.json")
    imported = read_session(path, fps=30)
    np.testing.assert_array_equal(imported.points_m, session.points_m)
    np.testing.assert_array_equal(imported.hand_state, session.hand_state)
    np.testing.assert_allclose(imported.time_s, session.time_s, rtol=0, atol=1e-12)
    robot = load_robot("nao")
    a = map_session(imported, robot).target_rad
    b = map_session(session, robot).target_rad
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)


def test_cli_map_and_import_take_fps(tmp_path):
    path = write_json(node_kinect2_frames(read_session(WAVE)), tmp_path / "wave.json")
    one_line_error(invoke("map", path, "--out", tmp_path / "run"),
                   "give the recording's frame rate with --fps")
    assert not (tmp_path / "run").exists()
    result = invoke("import", path, "--out", tmp_path / "s.parquet", "--fps", "30")
    assert result.exit_code == 0, result.output
    assert read_session(tmp_path / "s.parquet").n_frames == 146
    for bad in ("0", "nan", "inf", "2000"):
        one_line_error(invoke("import", path, "--out", tmp_path / "t.parquet", "--fps", bad),
                       "Invalid value for '--fps'", code=2)
    one_line_error(invoke("map", WAVE, "--out", tmp_path / "run", "--fps", "30"),
                   "--fps 30.0: a session file has its own times")


def test_exercisecheck_records_map_with_an_inferred_spine_shoulder(tmp_path):
    """An ideal skeleton (the synthetic wave without noise) written as ExerciseCheck records,
    joints 20..24 removed: import writes SpineShoulder as the documented estimate, inferred, and
    map runs end to end, its summary and report counting SpineShoulder inferred in every frame
    (every arm angle and the head pitch use it)."""
    session = synthesize("wave", noise=False).session
    records = [frame["bodies"][2] for frame in node_kinect2_frames(session)]
    for record in records:
        record["joints"] = record["joints"][:20]
    path = write_json(records, tmp_path / "ec.json")
    result = invoke("import", path, "--out", tmp_path / "ec.parquet", "--fps", "30")
    assert result.exit_code == 0, result.output
    imported = read_session(tmp_path / "ec.parquet")
    p = session.points_m
    ss = JOINT_INDEX["SpineShoulder"]
    expected = (0.59 * p[:, JOINT_INDEX["Neck"]] + 0.57 * p[:, JOINT_INDEX["SpineMid"]]
                - 0.16 * p[:, JOINT_INDEX["SpineBase"]])
    np.testing.assert_allclose(imported.points_m[:, ss], expected, rtol=0, atol=1e-12)
    assert (imported.joint_state[:, ss] == 1).all()
    np.testing.assert_array_equal(imported.points_m[:, :20], p[:, :20])

    n = session.n_frames
    result = invoke("map", path, "--out", tmp_path / "run", "--fps", "30")
    assert result.exit_code == 0, result.output
    assert f"{n} frames ({n} valid" in result.stdout
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["inferred_points"] == {"SpineShoulder": n}
    assert summary["inferred_frames"] == n == summary["valid_frames"]
    report = (tmp_path / "run" / "report.md").read_text()
    assert f"| Kinect points only inferred (frames) | SpineShoulder {n} |" in report
    # under the "hold" policy inferred points are not used: no frame can be mapped
    config = tmp_path / "hold.toml"
    config.write_text('[mapping]\ninferred_policy = "hold"\n')
    one_line_error(invoke("map", path, "--out", tmp_path / "held", "--fps", "30",
                          "--config", config), "no frame can be mapped")
    assert not (tmp_path / "held").exists()
