"""Session files in the wide format: reading, defaults, every input error, exact round trips."""

from __future__ import annotations

import gzip
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from imitate_eval.errors import OutputError, SessionInputError
from imitate_eval.ingest import read_session, session_from_frame, session_to_frame, write_session
from imitate_eval.session import Session, make_session
from imitate_eval.skeleton import KINECT_JOINTS

N_JOINTS = 25
COORDINATES = [f"{j}_{a}" for j in KINECT_JOINTS for a in "xyz"]


def assert_sessions_equal(a: Session, b: Session) -> None:
    """Every field equal, exactly (NaN equal to NaN), dtypes included; the source aside."""
    for name in ("frame", "time_s", "points_m", "joint_state", "hand_state"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype, name
        np.testing.assert_array_equal(x, y, err_msg=name, strict=True)
    assert (a.face_angles_rad is None) == (b.face_angles_rad is None)
    if a.face_angles_rad is not None:
        np.testing.assert_array_equal(a.face_angles_rad, b.face_angles_rad, strict=True)
    assert list(a.truth_rad) == list(b.truth_rad)
    for name in a.truth_rad:
        np.testing.assert_array_equal(a.truth_rad[name], b.truth_rad[name], strict=True)
    assert a.body_id == b.body_id
    assert (a.floor_plane is None) == (b.floor_plane is None)
    if a.floor_plane is not None:
        np.testing.assert_array_equal(a.floor_plane, b.floor_plane, strict=True)


def standing_points(n: int) -> np.ndarray:
    """``(n, 25, 3)``: joint j at (0.01 j, 1 - 0.04 j, 2 + 0.001 j) plus 0.001 m per frame
    (modulo 100 frames, to stay in view)."""
    j = np.arange(N_JOINTS)
    base = np.stack([0.01 * j, 1.0 - 0.04 * j, 2.0 + 0.001 * j], axis=1)
    return base[None] + 0.001 * (np.arange(n) % 100)[:, None, None]


def wide_table(n: int = 4, **extra) -> pd.DataFrame:
    points = standing_points(n)
    table = pd.DataFrame(points.reshape(n, 75), columns=COORDINATES)
    for name, values in extra.items():
        table[name] = values
    return table


def write_csv(path: Path, table: pd.DataFrame) -> Path:
    table.to_csv(path, index=False)
    return path


def error_of(path: Path, body: int | None = None) -> str:
    with pytest.raises(SessionInputError) as info:
        read_session(path, body=body)
    message = str(info.value)
    assert "\n" not in message
    assert message.startswith(str(path)), message
    return message


# --- reading and defaults ---------------------------------------------------------------------

def test_minimal_csv_gets_the_documented_defaults(tmp_path):
    # Columns in reverse order: values must be found by name, not position.
    table = wide_table(3)
    path = write_csv(tmp_path / "minimal.csv", table[table.columns[::-1]])
    session = read_session(path)
    np.testing.assert_array_equal(session.points_m, standing_points(3))
    np.testing.assert_array_equal(session.frame, [0, 1, 2])
    np.testing.assert_allclose(session.time_s, [0, 1 / 30, 2 / 30], rtol=0, atol=1e-15)
    assert (session.joint_state == 2).all()
    assert (session.hand_state == 0).all()
    assert session.face_angles_rad is None and session.truth_rad == {} and session.body_id is None
    assert session.source == path


def test_every_optional_column_is_read(tmp_path):
    table = wide_table(3, frame=[10, 12, 13], time_s=[0.5, 0.6, 0.75],
                       ElbowLeft_state=[2, 1, 0], hand_left_state=[2, 3, 4],
                       hand_right_state=[0, 1, 2], head_pitch=[0.1, 0.2, np.nan],
                       head_yaw=[-0.1, 0.0, np.nan], head_roll=[0.0, 0.05, np.nan],
                       true_LShoulderPitch=[1.5, 1.4, 1.3], body_id=[7, 7, 7])
    session = read_session(write_csv(tmp_path / "full.csv", table))
    np.testing.assert_array_equal(session.frame, [10, 12, 13])
    np.testing.assert_array_equal(session.time_s, [0.5, 0.6, 0.75])
    elbow = KINECT_JOINTS.index("ElbowLeft")
    np.testing.assert_array_equal(session.joint_state[:, elbow], [2, 1, 0])
    assert (np.delete(session.joint_state, elbow, axis=1) == 2).all()  # the others: default
    np.testing.assert_array_equal(session.hand_state, [[2, 0], [3, 1], [4, 2]])
    np.testing.assert_array_equal(session.face_angles_rad[:2], [[0.1, -0.1, 0.0],
                                                                [0.2, 0.0, 0.05]])
    assert np.isnan(session.face_angles_rad[2]).all()  # face not tracked in that frame
    np.testing.assert_array_equal(session.truth_rad["LShoulderPitch"], [1.5, 1.4, 1.3])
    assert session.body_id == 7


def test_nan_joint_marked_not_tracked_is_carried_as_missing(tmp_path):
    table = wide_table(3, WristRight_state=[2, 0, 2])
    table.loc[1, ["WristRight_x", "WristRight_y", "WristRight_z"]] = np.nan
    session = read_session(write_csv(tmp_path / "gap.csv", table))
    wrist = KINECT_JOINTS.index("WristRight")
    assert session.n_frames == 3  # no row dropped
    assert np.isnan(session.points_m[1, wrist]).all()
    assert session.joint_state[1, wrist] == 0
    assert not session.tracked[1, wrist] and session.tracked[0, wrist]


def test_without_state_columns_an_empty_joint_is_not_tracked(tmp_path):
    table = wide_table(2)
    table.loc[0, "Head_y"] = np.nan
    session = read_session(write_csv(tmp_path / "nostate.csv", table))
    head = KINECT_JOINTS.index("Head")
    assert session.joint_state[0, head] == 0 and session.joint_state[1, head] == 2


def test_parquet_and_gzip_csv_read_the_same_values(tmp_path):
    table = wide_table(5, frame=np.arange(5), hand_left_state=[0, 1, 2, 3, 4])
    table.to_parquet(tmp_path / "s.parquet", index=False)
    table.to_csv(tmp_path / "s.csv.gz", index=False, compression="gzip")
    a = read_session(tmp_path / "s.parquet")
    b = read_session(tmp_path / "s.csv.gz")
    np.testing.assert_array_equal(a.points_m, standing_points(5))
    assert_sessions_equal(a, b)


# --- round trips ------------------------------------------------------------------------------

def rich_session(n: int = 6) -> Session:
    rng = np.random.default_rng(3)
    points = standing_points(n) + rng.normal(scale=0.1, size=(n, N_JOINTS, 3))
    state = rng.integers(1, 3, size=(n, N_JOINTS)).astype(np.int8)
    points[2, 5] = np.nan
    state[2, 5] = 0
    points[3, 7, 1] = np.nan  # partly missing, not tracked: kept as it is
    state[3, 7] = 0
    face = rng.normal(scale=0.3, size=(n, 3))
    face[1] = np.nan
    return make_session(points, source="rich.csv", time_s=np.cumsum(rng.uniform(0.01, 0.07, n)),
                        frame=np.arange(n) * 2 + 5, joint_state=state,
                        hand_state=rng.integers(0, 5, size=(n, 2)), face_angles_rad=face,
                        truth_rad={"LShoulderPitch": rng.normal(size=n),
                                   "RKneePitch": rng.normal(size=n)},
                        body_id=72057594037928243)  # a real Kinect trackingId, > 2**53


@pytest.mark.parametrize("suffix", [".parquet", ".csv", ".csv.gz"])
def test_round_trip_is_exact(tmp_path, suffix):
    session = rich_session()
    path = write_session(session, tmp_path / f"out{suffix}")
    assert path == tmp_path / f"out{suffix}"
    assert [p.name for p in tmp_path.iterdir()] == [path.name]  # no temporary left behind
    back = read_session(path)
    assert back.source == path
    assert_sessions_equal(session, back)


def test_csv_gz_is_gzip_and_csv_is_text(tmp_path):
    session = rich_session()
    gz = write_session(session, tmp_path / "a.csv.gz")
    text = write_session(session, tmp_path / "a.csv")
    assert gzip.decompress(gz.read_bytes()) == text.read_bytes()
    header = text.read_text().splitlines()[0].replace('"', "").split(",")
    assert header[:6] == ["frame", "time_s", "SpineBase_x", "SpineBase_y", "SpineBase_z",
                          "SpineBase_state"]
    assert header[-1] == "body_id" and "true_RKneePitch" in header and "head_roll" in header


finite_metres = st.floats(min_value=-8.0, max_value=8.0, allow_nan=False, allow_subnormal=True)


@settings(max_examples=25, deadline=None)
@given(data=st.data(), n=st.integers(1, 4), suffix=st.sampled_from([".parquet", ".csv",
                                                                   ".csv.gz"]))
def test_round_trip_property(tmp_path_factory, data, n, suffix):
    points = np.array(data.draw(st.lists(finite_metres, min_size=n * 75, max_size=n * 75)))
    points = points.reshape(n, N_JOINTS, 3)
    state = np.array(data.draw(st.lists(st.integers(0, 2), min_size=n * 25, max_size=n * 25)),
                     dtype=np.int8).reshape(n, N_JOINTS)
    state[0, 0] = 2  # a session tracks some joint in some frame (else it is an error)
    points[state == 0] = np.where(data.draw(st.booleans()), np.nan, points[state == 0])
    # frame steps in seconds, as a recording has them (else the times are refused)
    steps = data.draw(st.lists(st.floats(1e-3, 1.0), min_size=n, max_size=n))
    session = make_session(points, time_s=np.cumsum(steps), joint_state=state,
                           truth_rad={"HeadYaw": np.array(data.draw(
                               st.lists(st.floats(-3, 3), min_size=n, max_size=n)))})
    path = write_session(session, tmp_path_factory.mktemp("rt") / f"s{suffix}")
    assert_sessions_equal(session, read_session(path))


def test_session_frame_round_trip_without_files():
    session = rich_session()
    assert_sessions_equal(session, session_from_frame(session_to_frame(session), "mem"))


def test_write_refuses_an_unknown_suffix_and_writes_nothing(tmp_path):
    with pytest.raises(SessionInputError, match=r"cannot write a session as '\.txt'"):
        write_session(rich_session(), tmp_path / "out.txt")
    assert list(tmp_path.iterdir()) == []


def test_a_failed_write_leaves_the_old_file(tmp_path, monkeypatch):
    import pyarrow.parquet as pq

    path = write_session(rich_session(), tmp_path / "s.parquet")
    before = path.read_bytes()

    def disk_full(table, where):
        Path(where).write_bytes(b"PAR1 half a file")
        raise OSError("No space left on device")

    monkeypatch.setattr(pq, "write_table", disk_full)
    with pytest.raises(OutputError, match="s.parquet: cannot be written: No space left"):
        write_session(rich_session(), path)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["s.parquet"]


# --- errors: one line each, naming file, row and/or column -----------------------------------

def test_missing_file(tmp_path):
    assert "file not found" in error_of(tmp_path / "nope.csv")


@pytest.mark.parametrize("name", ["empty.csv", "empty.parquet", "empty.skeleton"])
def test_empty_file(tmp_path, name):
    path = tmp_path / name
    path.write_bytes(b"")
    assert error_of(path).endswith("file is empty")


def test_empty_gzip_and_blank_text(tmp_path):
    gz = tmp_path / "empty.csv.gz"
    gz.write_bytes(gzip.compress(b""))
    assert error_of(gz).endswith("file is empty")
    blank = tmp_path / "blank.csv"
    blank.write_text("\n  \n")
    assert error_of(blank).endswith("file is empty")


def test_binary_garbage_with_csv_suffix(tmp_path):
    path = tmp_path / "garbage.csv"
    path.write_bytes(bytes(range(256)) * 8)
    assert "binary content: not a text file" in error_of(path)


def test_garbage_with_parquet_suffix(tmp_path):
    path = tmp_path / "garbage.parquet"
    path.write_bytes(b"frame,time_s\n1,2\n")
    assert "not a readable Parquet file" in error_of(path)


def test_garbage_with_gzip_suffix(tmp_path):
    path = tmp_path / "garbage.csv.gz"
    path.write_bytes(b"frame,time_s\n1,2\n")
    assert "not a readable gzip file" in error_of(path)


@pytest.mark.parametrize("name", ["session.txt", "session", "session.xlsx"])
def test_wrong_suffix(tmp_path, name):
    path = tmp_path / name
    path.write_text("frame\n1\n")
    assert "unsupported file type" in error_of(path)


def test_header_only(tmp_path):
    path = tmp_path / "header.csv"
    path.write_text(",".join(["frame", *COORDINATES]) + "\n")
    assert error_of(path).endswith("has a header but no data rows")


def test_parquet_without_rows(tmp_path):
    path = tmp_path / "norows.parquet"
    wide_table(0).to_parquet(path, index=False)
    assert "no data rows" in error_of(path)


def test_missing_joint_column_is_named(tmp_path):
    path = write_csv(tmp_path / "m.csv", wide_table(2).drop(columns=["ElbowLeft_y"]))
    assert error_of(path).endswith("missing required column ElbowLeft_y")


def test_headerless_numbers_hint_at_the_missing_header(tmp_path):
    path = tmp_path / "noheader.csv"
    path.write_text("1,2,3\n4,5,6\n")
    assert "line 1 holds numbers, not column names: the header row is missing" in error_of(path)


def test_a_first_row_longer_than_the_header_is_not_taken_for_an_index(tmp_path):
    # pandas would silently use the surplus fields as the row index and shift every column
    lines = wide_table(3).to_csv(index=False).splitlines()  # coordinates only
    lines[1] += ",0.5"
    path = tmp_path / "long.csv"
    path.write_text("\n".join(lines) + "\n")
    assert error_of(path).endswith(f"data row 1: {len(lines[0].split(',')) + 1} fields, more "
                                   f"than the header's {len(lines[0].split(','))}")


def test_duplicated_header_column(tmp_path):
    table = wide_table(2)
    path = tmp_path / "dup.csv"
    text = table.to_csv(index=False).splitlines()
    text[0] += ",Head_x"
    path.write_text("\n".join([text[0]] + [line + ",0.1" for line in text[1:]]) + "\n")
    assert "header: column Head_x appears more than once" in error_of(path)


def test_non_numeric_value_names_column_and_row(tmp_path):
    table = wide_table(4).astype(object)
    table.loc[2, "WristRight_z"] = "abc"  # third data row: line 4 of the file
    path = write_csv(tmp_path / "text.csv", table)
    assert error_of(path).endswith("data row 3, column WristRight_z: 'abc' is not a number")


def test_non_integer_state_and_out_of_range_state(tmp_path):
    path = write_csv(tmp_path / "s.csv", wide_table(3, KneeLeft_state=[2, 1.5, 2]))
    assert error_of(path).endswith("data row 2, column KneeLeft_state: 1.5 is not an integer")
    path = write_csv(tmp_path / "s3.csv", wide_table(3, KneeLeft_state=[2, 2, 3]))
    assert "data row 3, column KneeLeft_state: 3 is not a tracking state" in error_of(path)


def test_hand_state_out_of_range(tmp_path):
    path = write_csv(tmp_path / "h.csv", wide_table(2, hand_right_state=[7, 0]))
    assert "data row 1, column hand_right_state: 7 is not a hand state" in error_of(path)


@pytest.mark.parametrize("state", [2, 1])
def test_nan_in_a_tracked_joint_names_row_and_joint(tmp_path, state):
    table = wide_table(4, ElbowRight_state=[2, 2, state, 2])
    table.loc[2, "ElbowRight_y"] = np.nan
    message = error_of(write_csv(tmp_path / "nan.csv", table))
    assert "data row 3, joint ElbowRight: coordinates" in message
    assert f"(state {state})" in message


def test_inf_without_state_column_is_an_error(tmp_path):
    table = wide_table(3)
    table.loc[1, "AnkleLeft_x"] = np.inf
    message = error_of(write_csv(tmp_path / "inf.csv", table))
    assert "data row 2, joint AnkleLeft: coordinates (inf," in message


def test_millimetres_are_recognised(tmp_path):
    table = wide_table(3) * 1000.0
    assert "look like millimetres" in error_of(write_csv(tmp_path / "mm.csv", table))


def test_metres_far_from_the_sensor_are_not_millimetres(tmp_path):
    table = wide_table(3)
    table[[c for c in COORDINATES if c.endswith("_z")]] += 6.0  # 8 m: far, still metres
    assert read_session(write_csv(tmp_path / "far.csv", table)).n_frames == 3


def test_frames_not_strictly_increasing(tmp_path):
    path = write_csv(tmp_path / "f.csv", wide_table(4, frame=[0, 1, 1, 2]))
    assert error_of(path).endswith(
        "data row 3: frame 1 is not greater than frame 1 of data row 2 (frames must strictly "
        "increase)")


def test_times_not_strictly_increasing(tmp_path):
    path = write_csv(tmp_path / "t.csv", wide_table(4, time_s=[0.0, 0.1, 0.3, 0.2]))
    assert "data row 4: time_s 0.2 is not greater than 0.3 of data row 3" in error_of(path)


def test_empty_time_cell(tmp_path):
    path = write_csv(tmp_path / "t.csv", wide_table(3, time_s=[0.0, np.nan, 0.2]))
    assert "data row 2, column time_s: nan is not a finite time" in error_of(path)


def test_partial_face_angles(tmp_path):
    path = write_csv(tmp_path / "face.csv", wide_table(2, head_yaw=[0.1, 0.2]))
    assert "column head_yaw needs head_pitch, head_roll as well" in error_of(path)


def test_face_angles_in_degrees(tmp_path):
    path = write_csv(tmp_path / "deg.csv", wide_table(2, head_pitch=[5.0, 10.0],
                                                      head_yaw=[30.0, 45.0],
                                                      head_roll=[0.0, 0.0]))
    # 5 rad is a possible (if odd) pitch; 30 in row 1 is the first value beyond one turn.
    assert "data row 1, column head_yaw: 30.0 is not an angle in radians" in error_of(path)


# --- body selection ---------------------------------------------------------------------------

def two_body_file(tmp_path) -> Path:
    table = wide_table(6, frame=[0, 0, 1, 1, 2, 2], body_id=[5, 9, 5, 9, 5, 9])
    table.loc[table.body_id == 9, COORDINATES] += 0.5  # tell the bodies apart
    return write_csv(tmp_path / "two.csv", table)


def test_several_bodies_need_body(tmp_path):
    assert error_of(two_body_file(tmp_path)).endswith(
        "column body_id holds several bodies (5, 9); choose one with --body")


@pytest.mark.parametrize("body,rows,shift", [(5, [0, 2, 4], 0.0), (9, [1, 3, 5], 0.5)])
def test_body_selects_its_rows(tmp_path, body, rows, shift):
    session = read_session(two_body_file(tmp_path), body=body)
    assert session.body_id == body
    np.testing.assert_array_equal(session.frame, [0, 1, 2])
    np.testing.assert_allclose(session.points_m, standing_points(6)[rows] + shift, atol=1e-12)


def test_unknown_body(tmp_path):
    assert error_of(two_body_file(tmp_path), body=3).endswith(
        "--body 3: no such body_id (present: 5, 9)")


def test_body_without_body_id_column(tmp_path):
    path = write_csv(tmp_path / "one.csv", wide_table(2))
    assert "--body 1: the file has no body_id column" in error_of(path, body=1)


def test_row_numbers_after_body_selection_are_the_files(tmp_path):
    table = wide_table(6, frame=[0, 0, 1, 1, 1, 2], body_id=[5, 9, 5, 9, 5, 9])
    path = write_csv(tmp_path / "two.csv", table)
    # body 5 has frames 0, 1, 1 in data rows 1, 3, 5
    assert error_of(path, body=5).endswith(
        "data row 5: frame 1 is not greater than frame 1 of data row 3 (frames must strictly "
        "increase)")


# --- speed ------------------------------------------------------------------------------------

@pytest.mark.slow
def test_100k_frames_read_in_seconds(tmp_path):
    n = 100_000
    session = make_session(standing_points(n), hand_state=np.full((n, 2), 2))
    for suffix in (".csv", ".parquet"):
        path = write_session(session, tmp_path / f"big{suffix}")
        start = time.perf_counter()
        back = read_session(path)
        elapsed = time.perf_counter() - start
        assert back.n_frames == n
        assert elapsed < 5.0, f"{suffix}: {elapsed:.1f} s"


# --- the floor plane (Kinect FloorClipPlane) ----------------------------------------------------

def floor_columns(n: int) -> dict[str, np.ndarray]:
    # a sensor pitched 0.1 rad down, 0.9 m above the floor; frame 1 found no floor (zeros) and
    # frame 2 left the cells empty
    normal = np.array([0.0, np.cos(0.1), -np.sin(0.1)])
    plane = np.tile(np.append(normal, 0.9), (n, 1))
    plane[1] = 0.0
    plane[2] = np.nan
    return {name: plane[:, k] for k, name in enumerate(("floor_x", "floor_y", "floor_z",
                                                         "floor_w"))}


@pytest.mark.parametrize("suffix", [".csv", ".parquet"])
def test_floor_plane_columns_round_trip(tmp_path, suffix):
    session = make_session(standing_points(4), floor_plane=np.column_stack(
        list(floor_columns(4).values())))
    back = read_session(write_session(session, tmp_path / f"floor{suffix}"))
    assert_sessions_equal(session, back)
    assert back.floor_plane[0, 3] == 0.9 and (back.floor_plane[1] == 0).all()


def test_a_floor_plane_needs_all_four_columns_and_a_unit_normal(tmp_path):
    columns = floor_columns(4)
    partial = write_csv(tmp_path / "partial.csv", wide_table(4, floor_x=columns["floor_x"]))
    assert "column floor_x needs floor_y, floor_z, floor_w as well" in error_of(partial)
    columns["floor_y"] = np.array([np.cos(0.1), 0.0, np.nan, 3.0])   # row 4: |n| about 3
    bad = write_csv(tmp_path / "bad.csv", wide_table(4, **columns))
    message = error_of(bad)
    assert "data row 4, columns floor_x, floor_y, floor_z, floor_w" in message
    assert "is not a floor plane" in message
