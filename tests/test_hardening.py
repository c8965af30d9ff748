"""Issue 15's attack classes, one test (or parametrised family) each: every one ends in exit 1
(2 for check's unusable folders) and one line that names the file, the field and the problem;
nothing is written where the input was bad.

The faults that need other processes or file systems (signals, full and read-only disks,
concurrent runs) are in test_faults.py; the property-based fuzzer is test_fuzz.py.
"""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from hardening_helpers import (
    KINECTREADER,
    KINECTRON,
    NTU,
    REPO,
    WAVE,
    invoke,
    one_line_error,
    short_table,
)
from imitate_eval import __version__

# --------------------------------------------------------------------------- output folders


@pytest.fixture
def no_work(monkeypatch):
    """Make every command's work fail loudly: an output error must come before it."""

    def work(*_args, **_kwargs):
        raise AssertionError("the work started before the output was checked")

    import imitate_eval.batch
    import imitate_eval.compare
    import imitate_eval.importers
    import imitate_eval.learn
    import imitate_eval.pipeline
    import imitate_eval.synth

    monkeypatch.setattr(imitate_eval.pipeline, "run_pipeline", work)
    monkeypatch.setattr(imitate_eval.compare, "compare_one_session", work)
    monkeypatch.setattr(imitate_eval.batch, "evaluate_task", work)
    monkeypatch.setattr(imitate_eval.learn, "learn_motion", work)
    monkeypatch.setattr(imitate_eval.synth, "synthesize", work)
    monkeypatch.setattr(imitate_eval.importers, "import_recording", work)


def _output_cases(tmp_path: Path) -> list[tuple[list[object], str]]:
    a_file = tmp_path / "a_file"
    a_file.write_text("mine")
    folder = tmp_path / "folder"
    folder.mkdir()
    under = "a_file is a file, so no folder can be made under it"
    return [
        (["map", WAVE, "--out", a_file / "run"], under),
        (["map", WAVE, "--out", a_file], "--out names a file, not a folder"),
        (["compare", WAVE, "--variants", "galvvj", "--jobs", "1", "--out", a_file],
         "--out names a file, not a folder"),
        (["compare", WAVE, "--variants", "galvvj", "--jobs", "1", "--out", a_file / "c"], under),
        (["batch", WAVE, "--jobs", "1", "--out", a_file], "--out names a file, not a folder"),
        (["batch", WAVE, "--jobs", "1", "--out", a_file / "b"], under),
        (["synth", "wave", "--out", a_file], "--out names a file, not a folder"),
        (["synth", "wave", "--out", a_file / "s"], under),
        (["import", KINECTRON, "--out", a_file / "x.parquet"], under),
        (["import", KINECTRON, "--out", folder], "--out names a folder; give a file name"),
        (["learn", WAVE, WAVE, "--joints", "RShoulderPitch", "--out", a_file],
         "--out names a file, not a folder"),
    ]


def test_out_at_or_under_a_file_is_refused_before_any_work(tmp_path, no_work):
    for args, fragment in _output_cases(tmp_path):
        one_line_error(invoke(*args), fragment)
    assert (tmp_path / "a_file").read_text() == "mine"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a_file", "folder"]
    assert not list((tmp_path / "folder").iterdir())


def test_default_reports_that_is_a_file(tmp_path, monkeypatch, no_work):
    monkeypatch.chdir(tmp_path)
    Path("reports").write_text("not a folder")
    one_line_error(invoke("map", WAVE), "reports is a file, so no folder can be made under it")
    one_line_error(invoke("synth", "wave"), "reports is a file")
    assert Path("reports").read_text() == "not a folder"


def test_out_empty_or_the_current_folder_is_never_replaced(tmp_path, monkeypatch, no_work):
    monkeypatch.chdir(tmp_path)
    Path("keep.txt").write_text("x")
    for out in ("", ".", str(tmp_path), str(tmp_path.parent)):
        one_line_error(invoke("map", WAVE, "--out", out), "--out is the current folder")
    assert Path("keep.txt").read_text() == "x"


def test_synth_writes_nothing_the_project_ships_by_default(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    result = invoke("synth", "wave", "--demonstrators", "short")
    assert result.exit_code == 0, result.output
    assert [p.relative_to(tmp_path).as_posix() for p in tmp_path.rglob("*.parquet")] \
        == ["reports/synthetic/wave_short.parquet"]


@pytest.mark.parametrize("args, fragment", [
    (["map"], "Missing argument"),
    (["map", "x.parquet", "--bogus"], "No such option: --bogus"),
    (["synth", "wave", "--seed", "abc"], "Invalid value for '--seed'"),
    (["check", "run"], "Missing option '--golden'"),
    (["nonsense"], "No such command 'nonsense'"),
])
def test_usage_errors_are_one_line_too(args, fragment):
    line = one_line_error(invoke(*args), fragment, code=2)
    assert line.endswith("--help')")


def test_help_is_still_help():
    result = invoke("map", "--help")
    assert result.exit_code == 0 and "--out" in result.output


def test_version():
    result = invoke("--version")
    assert result.exit_code == 0 and result.output.strip() == f"imitate-eval {__version__}"


# --------------------------------------------------------------------------- numbers at the edges


def _kinectron_with(tmp_path: Path, record: int = 0, **fields) -> Path:
    records = json.loads(KINECTRON.read_text())
    records[record].update(fields)
    path = tmp_path / "k.json"
    path.write_text(json.dumps(records))  # allow_nan: Infinity and NaN are written as such
    return path


@pytest.mark.parametrize("value, fragment", [
    (float("inf"), "frame 0: trackingId inf is not a finite number"),
    (float("nan"), "frame 0: trackingId nan is not a finite number"),
    (2**70, "frame 0: trackingId 1180591620717411303424 is outside [0, 9.22337e+18]"),
    (1.5, "frame 0: trackingId 1.5 is not a whole number"),
    (True, "frame 0: trackingId True is not a number"),
    ("abc", "frame 0: trackingId 'abc' is not a number"),
    (-1, "frame 0: trackingId -1 is outside"),
])
def test_kinectron_tracking_ids_at_the_edges(tmp_path, value, fragment):
    path = _kinectron_with(tmp_path, trackingId=value)
    one_line_error(invoke("import", path, "--out", tmp_path / "s.parquet"), fragment)
    assert not (tmp_path / "s.parquet").exists()


@pytest.mark.parametrize("record, field, value, fragment", [
    (0, "leftHandState", 7, "frame 0: leftHandState 7 is outside [0, 4]"),
    (0, "leftHandState", 2.5, "leftHandState 2.5 is not a whole number"),
    (0, "record_timestamp", "11", "frame 0: record_timestamp '11' is not a number"),
    (4, "record_timestamp", 1e300, "frame 4, column record_timestamp (ms): the time jumps by "
                                   "1e+297 s after frame 2"),
    (4, "record_timestamp", 44000, "column record_timestamp (ms): the median step between "
                                   "frames is 21.99, not about 1/30 s"),
])
def test_kinectron_numbers_at_the_edges(tmp_path, record, field, value, fragment):
    path = _kinectron_with(tmp_path, record, **{field: value})
    one_line_error(invoke("import", path, "--out", tmp_path / "s.parquet"), fragment)


def test_kinectron_coordinates_must_be_json_numbers(tmp_path):
    records = json.loads(KINECTRON.read_text())
    records[2]["joints"][5]["cameraY"] = "0.4"  # numpy would read this text as 0.4
    path = tmp_path / "k.json"
    path.write_text(json.dumps(records))
    one_line_error(invoke("import", path, "--out", tmp_path / "s.parquet"),
                   "frame 2, joint ElbowLeft: cameraY '0.4' is not a number")
    records[2]["joints"][5]["cameraY"] = 10**400
    path.write_text(json.dumps(records))
    one_line_error(invoke("import", path, "--out", tmp_path / "s.parquet"),
                   "frame 2, joint ElbowLeft: cameraY", "is outside [-100, 100]")


def test_json_nested_200000_deep(tmp_path):
    path = tmp_path / "deep.json"
    path.write_text("[" * 200_000 + "]" * 200_000)
    one_line_error(invoke("map", path, "--out", tmp_path / "run"),
                   "deep.json: not readable JSON: nested too deeply")
    assert not (tmp_path / "run").exists()


def test_kinectreader_timestamp_beyond_int64(tmp_path):
    lines = KINECTREADER.read_text().splitlines()
    first = lines[1].split(",", 1)
    lines[1] = f"{10**20},{first[1]}"
    path = tmp_path / "kr.csv"
    path.write_text("\n".join(lines) + "\n")
    one_line_error(invoke("map", path, "--out", tmp_path / "run"),
                   f"line 2: timestamp {10**20} is beyond 2**63 - 1 ticks")


def test_kinectreader_timestamps_in_another_unit(tmp_path):
    lines = KINECTREADER.read_text().splitlines()
    fields = [line.split(",", 1) for line in lines]
    # milliseconds written where 100-ns ticks belong: frames 33 "ticks" (3.3 us) apart
    path = tmp_path / "kr.csv"
    path.write_text("".join(f"{1000 + 33 * i},{rest}\n" for i, (_, rest) in enumerate(fields)))
    one_line_error(invoke("map", path, "--out", tmp_path / "run"),
                   "column timestamp (100-ns ticks): the median step between frames is 3.3e-06,"
                   " not about 1/30 s as from a Kinect v2 at 30 frames/s; the format wants "
                   "seconds")


@pytest.mark.parametrize("suffix", [".csv", ".parquet"])
def test_frame_numbers_from_2_63(tmp_path, suffix):
    table = short_table()
    table["frame"] = np.arange(len(table), dtype=np.uint64) + np.uint64(2**63)
    path = tmp_path / f"s{suffix}"
    table.to_csv(path, index=False) if suffix == ".csv" else table.to_parquet(path)
    one_line_error(invoke("map", path, "--out", tmp_path / "run"),
                   "data row 1, column frame: 9223372036854775808 is beyond 9.007e+15")
    table["frame"] = np.arange(len(table), dtype=np.int64) + 2**62  # signed, still absurd
    table.to_csv(path, index=False) if suffix == ".csv" else table.to_parquet(path)
    one_line_error(invoke("map", path, "--out", tmp_path / "run"), "column frame", "beyond")
    assert not (tmp_path / "run").exists()


def test_coordinates_of_1e300(tmp_path):
    table = short_table()
    table.loc[3, "Head_y"] = 1e300
    path = tmp_path / "s.csv"
    table.to_csv(path, index=False)
    one_line_error(invoke("map", path, "--out", tmp_path / "run"),
                   "data row 4, column Head_y: 1e+300 m is beyond 100 m from the sensor")


@pytest.mark.parametrize("column, make, kind", [
    ("SpineBase_x", lambda c: c > 0, "bool"),
    ("SpineBase_x", lambda c: pd.to_datetime(c * 1e9), "timestamp[ns]"),
    ("Head_z", lambda c: [[v] for v in c], "list<element: double>"),
    ("time_s", lambda c: c.astype(str), "large_string"),
])
def test_number_columns_of_other_types_in_parquet(tmp_path, column, make, kind):
    table = short_table()
    table[column] = make(table[column])
    path = tmp_path / "s.parquet"
    table.to_parquet(path)
    one_line_error(invoke("map", path, "--out", tmp_path / "run"),
                   f"column {column} is of Parquet type {kind}")


def test_boolean_coordinates_in_csv(tmp_path):
    table = short_table()
    table["KneeLeft_z"] = table["KneeLeft_z"] > 2.0
    path = tmp_path / "s.csv"
    table.to_csv(path, index=False)
    one_line_error(invoke("map", path, "--out", tmp_path / "run"),
                   "column KneeLeft_z holds true/false values, not numbers")


# --------------------------------------------------------------------------- time in another unit


@pytest.mark.parametrize("scale, offset, guess", [
    (1e3, 0.0, "the median step between frames is 33.33, not about 1/30 s as from a Kinect v2 "
               "at 30 frames/s; the format wants seconds (are these milliseconds?)"),
    (1e6, 0.0, "median step between frames is 3.333e+04, not about 1/30 s as from a Kinect v2 "
               "at 30 frames/s; the format wants seconds (are these microseconds?)"),
    (1e9, 1.7e18, "(are these nanoseconds?)"),  # a Unix timestamp in nanoseconds
    (1 / 60, 0.0, "(are these minutes?)"),
])
def test_time_s_not_in_seconds(tmp_path, scale, offset, guess):
    table = short_table()
    table["time_s"] = offset + table["time_s"] * scale
    path = tmp_path / "s.csv"
    table.to_csv(path, index=False)
    one_line_error(invoke("map", path, "--out", tmp_path / "run"), "column time_s: ", guess)
    assert not (tmp_path / "run").exists()


def test_a_time_jump_is_named_with_its_row(tmp_path):
    table = short_table()
    table.loc[20:, "time_s"] += 1e9
    path = tmp_path / "s.parquet"
    table.to_parquet(path)
    one_line_error(invoke("map", path, "--out", tmp_path / "run"),
                   "data row 21, column time_s: the time jumps by 1e+09 s after data row 20")


def test_frame_numbers_in_milliseconds_without_time_s(tmp_path):
    table = short_table().drop(columns="time_s")
    table["frame"] = table["frame"] * 33
    path = tmp_path / "s.csv"
    table.to_csv(path, index=False)
    one_line_error(invoke("map", path, "--out", tmp_path / "run"),
                   "column frame (there is no time_s: time = frame / 30): the median step "
                   "between frames is 1.1, not about 1/30 s")


# --------------------------------------------------------------------------- nothing to map


def _without_points(keep: tuple[str, ...] = (), states: bool = True) -> pd.DataFrame:
    table = short_table()
    for column in table.columns:
        joint = column.rsplit("_", 1)[0]
        if column.endswith(("_x", "_y", "_z")) and joint not in keep:
            table[column] = np.nan
        if column.endswith("_state") and joint not in keep:
            table[column] = 0
    if not states:
        table = table.drop(columns=[c for c in table.columns if c.endswith("_state")])
    return table


@pytest.mark.parametrize("states", [True, False])
def test_a_session_without_any_tracked_point_is_an_error(tmp_path, states):
    path = tmp_path / "s.csv"
    _without_points(states=states).to_csv(path, index=False)
    one_line_error(invoke("map", path, "--out", tmp_path / "run"),
                   "no joint is tracked in any of the 30 frames")
    assert not (tmp_path / "run").exists()


def test_untracked_points_with_values_are_nothing_to_map(tmp_path):
    table = short_table()
    table[[c for c in table.columns if c.endswith("_state")]] = 0
    path = tmp_path / "s.parquet"
    table.to_parquet(path)
    one_line_error(invoke("map", path, "--out", tmp_path / "run"), "no joint is tracked")


def test_a_session_whose_frames_all_miss_a_needed_point_is_an_error(tmp_path):
    path = tmp_path / "s.parquet"
    _without_points(keep=("Head", "Neck", "SpineShoulder")).to_parquet(path)
    for args in (["map", path, "--out", tmp_path / "run"],
                 ["learn", path, WAVE, "--joints", "RShoulderPitch", "--out", tmp_path / "l"]):
        one_line_error(invoke(*args), "s.parquet: no frame can be mapped: in each of the 30 "
                                      "frames a point (or face angle) the mapping needs is "
                                      "missing")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.parquet"]


# --------------------------------------------------------------------------- configuration


@pytest.mark.parametrize("make, fragment", [
    (lambda p: p.mkdir(), "is not a regular file"),
    (lambda p: p.write_bytes(Path("/bin/sh").resolve().read_bytes()[:4096]
                             if Path("/bin/sh").exists() else b"\x7fELF\x00\x01"),
     "binary content: not a TOML text file"),
    (lambda p: p.write_bytes(b"[modes]\nh0_m = 0.05\n# caf\xe9\n"),
     "not UTF-8 text: line 3, byte 25 cannot be decoded"),
    (lambda p: p.write_text("x = " + "[" * 50_000 + "]" * 50_000),
     "not valid TOML"),
    (lambda p: p.write_text("modes = 3\n"), "[modes] must be a table"),
])
def test_bad_config_files(tmp_path, make, fragment):
    config = tmp_path / "c.toml"
    make(config)
    one_line_error(invoke("map", WAVE, "--out", tmp_path / "run", "--config", config), fragment)
    assert not (tmp_path / "run").exists()


# --------------------------------------------------------------------------- messages


def test_a_duplicated_parquet_column_is_one_short_line(tmp_path):
    table = pa.Table.from_pandas(short_table(), preserve_index=False)
    path = tmp_path / "dup.parquet"
    pq.write_table(pa.table(table.columns + [table.column(5)],
                            names=table.column_names + [table.column_names[5]]), path)
    line = one_line_error(invoke("map", path, "--out", tmp_path / "run"),
                          "dup.parquet: column SpineBase_state appears more than once")
    assert len(line) < 200


def test_a_bad_byte_deep_in_a_csv_is_placed_exactly(tmp_path):
    text = short_table(2000 // 30 * 30).to_csv(index=False).encode()
    offset = len(text) * 2 // 3  # far beyond the 64 kB sniffed at first and pandas' first block
    offset = text.index(b"\n", offset) + 3
    path = tmp_path / "s.csv"
    path.write_bytes(text[:offset] + b"\xff" + text[offset:])
    line_number = text[:offset].count(b"\n") + 1
    one_line_error(invoke("map", path, "--out", tmp_path / "run"),
                   f"not UTF-8 text: line {line_number}, byte {offset} cannot be decoded")


def test_a_csv_without_header_row(tmp_path):
    path = tmp_path / "s.csv"
    short_table().to_csv(path, index=False, header=False)
    one_line_error(invoke("map", path, "--out", tmp_path / "run"),
                   "line 1 holds numbers, not column names: the header row is missing")


def test_ntu_nan_tokens_count_as_values(tmp_path):
    lines = NTU.read_text().splitlines()
    # line 5 is the first joint line of body B in frame 0 (tracked, state 2)
    values = lines[4].split()
    assert len(values) == 12 and values[-1] == "2" and lines[2].startswith("72057594037931102")
    lines[4] = " ".join(["nan", "nan", "NaN"] + values[3:])
    path = tmp_path / "n.skeleton"
    path.write_text("\n".join(lines) + "\n")
    args = ("import", path, "--body", "72057594037931102", "--out", tmp_path / "n.parquet")
    one_line_error(invoke(*args), "frame 0, joint SpineBase: coordinates (nan, nan, nan) are "
                                  "not finite but the joint is tracked (state 2)")
    lines[4] = " ".join(["nan", "nan", "nan"] + values[3:-1] + ["0"])  # untracked: fine
    path.write_text("\n".join(lines) + "\n")
    result = invoke(*args)
    assert result.exit_code == 0, result.output


@pytest.mark.parametrize("count", ["inf", "nan", "1e400", "-1", "2.5", "1 2"])
def test_ntu_counts_that_are_no_whole_number(tmp_path, count):
    lines = NTU.read_text().splitlines()
    lines[0] = count  # the number of frames (found by the fuzzer: 'inf' crashed int())
    path = tmp_path / "n.skeleton"
    path.write_text("\n".join(lines) + "\n")
    one_line_error(invoke("import", path, "--out", tmp_path / "n.parquet"),
                   "line 1: expected the number of frames (one whole number), found")


# --------------------------------------------------------------------------- learn


def test_learn_exits_1_when_the_robot_check_fails(tmp_path, monkeypatch):
    import dataclasses

    import imitate_eval.learn as learn

    real_check = learn.check_on_robot

    def falls(motion, robot, **kwargs):
        check = real_check(motion, robot, simulate=False)
        return dataclasses.replace(check, simulated=True, com_outside_support_steps=7,
                                   n_balance_steps=120, max_tracking_error_rad=0.01)

    monkeypatch.setattr(learn, "check_on_robot", falls)
    out = tmp_path / "learned"
    result = invoke("learn", WAVE, REPO / "datasets/synthetic/wave_tall.parquet",
                    "--joints", "RShoulderPitch", "--components", "3", "--out", out)
    assert result.exit_code == 1, result.output
    last = result.output.strip().splitlines()[-1]
    assert last == (f"imitate-eval: the learned motion fails its check on the robot: the centre "
                    f"of mass left the support polygon in 7 of 120 balancer steps (see "
                    f"{out / 'learned.md'})")
    assert (out / "learned.csv").is_file()  # the files that show why are written


def test_robot_check_verdicts():
    from imitate_eval.learn import RobotCheck

    base = RobotCheck(robot="nao", joint_names=("HeadYaw",), lower_rad=np.zeros(1),
                      upper_rad=np.ones(1), clamped_rad=np.zeros((2, 1)), limit_steps=2,
                      limit_steps_by_joint={"HeadYaw": 2}, simulated=False,
                      simulation_note="simulation not requested")
    assert base.failure is None  # clamping alone is part of the check, not a failure
    import dataclasses

    balanced = dataclasses.replace(base, simulated=True, com_outside_support_steps=0,
                                   n_balance_steps=50)
    assert balanced.failure is None
    fell = dataclasses.replace(balanced, com_outside_support_steps=1)
    assert fell.failure == ("the centre of mass left the support polygon in 1 of 50 balancer "
                            "steps")
    failed = dataclasses.replace(base, simulation_failed=True,
                                 simulation_note="simulation failed: QP infeasible")
    assert failed.failure == "simulation failed: QP infeasible"


# --------------------------------------------------------------------------- check


def _run_folder(folder: Path, n: int = 6) -> Path:
    folder.mkdir(parents=True)
    pd.DataFrame({"frame": np.arange(n), "time_s": np.arange(n) / 30.0,
                  "valid": np.ones(n, bool), "wbf": np.full(n, 0.9)}
                 ).to_parquet(folder / "frames.parquet", index=False)
    pd.DataFrame({"joint": ["LKneePitch", "RKneePitch"], "mean_abs_error_rad": [0.1, 0.2],
                  "max_abs_error_rad": [0.3, 0.4], "max_phase": ["D", "S"]}
                 ).to_csv(folder / "joint_errors.csv", index=False)
    (folder / "summary.json").write_text(json.dumps(
        {"session": "take.parquet", "frames": n, "mean_wbf": 0.9, "frames_by_mode": {"double": n},
         "settings": {"modes": {"h0_m": 0.05}, "balance": {"dt_s": 0.02}}}))
    return folder


def _check(run: Path, gold: Path):
    return invoke("check", run, "--golden", gold)


@pytest.mark.parametrize("break_it, fragment", [
    (lambda g: pd.read_parquet(g / "frames.parquet").drop(columns="frame").to_parquet(
        g / "frames.parquet"), "frames.parquet of the golden outputs: no column frame"),
    (lambda g: pd.read_csv(g / "joint_errors.csv").drop(columns="joint").to_csv(
        g / "joint_errors.csv", index=False),
     "joint_errors.csv of the golden outputs: no column joint"),
    (lambda g: (g / "summary.json").write_text("[1, 2]"),
     "summary.json of the golden outputs: not a JSON object of figures (it holds a list)"),
    (lambda g: (g / "joint_errors.csv").write_text(
        (g / "joint_errors.csv").read_text().replace("0.3", "abc")),
     "joint_errors.csv of the golden outputs: column max_abs_error_rad, joint LKneePitch: "
     "'abc' is not a number"),
    (lambda g: (g / "summary.json").write_text(
        (g / "summary.json").read_text().replace('"mean_wbf": 0.9', '"mean_wbf": "0.9"')),
     "summary.json of the golden outputs: figure mean_wbf: '0.9' is not a number"),
    (lambda g: (g / "joint_errors.csv").write_text(
        (g / "joint_errors.csv").read_text().replace("RKneePitch", "LKneePitch")),
     "joint LKneePitch appears more than once"),
    (lambda g: (g / "frames.parquet").write_bytes(b"PAR1 not really"),
     "cannot read frames.parquet of the golden outputs"),
])
def test_malformed_golden_files_exit_2_naming_file_and_field(tmp_path, break_it, fragment):
    run = _run_folder(tmp_path / "run")
    gold = _run_folder(tmp_path / "gold")
    break_it(gold)
    one_line_error(_check(run, gold), fragment, code=2)


def test_a_nan_figure_is_a_difference(tmp_path):
    run = _run_folder(tmp_path / "run")
    gold = _run_folder(tmp_path / "gold")
    summary = json.loads((run / "summary.json").read_text())
    summary["mean_wbf"] = float("nan")  # json writes NaN, which Python reads back
    (run / "summary.json").write_text(json.dumps(summary))
    result = _check(run, gold)
    assert result.exit_code == 1
    assert "summary.json: mean_wbf differs (tolerance 1e-06) (0.9 -> nan)" in result.output
    summary["mean_wbf"] = None  # what the tool writes for an undefined figure
    (run / "summary.json").write_text(json.dumps(summary))
    assert "mean_wbf differs (tolerance 0) (0.9 -> None)" in _check(run, gold).output


def test_items_on_one_side_only_are_reported(tmp_path):
    run = _run_folder(tmp_path / "run")
    gold = _run_folder(tmp_path / "gold")
    summary = json.loads((run / "summary.json").read_text())
    summary["new_figure"] = 3
    summary["settings"]["modes"]["new_key"] = 1
    (run / "summary.json").write_text(json.dumps(summary))
    errors = pd.read_csv(run / "joint_errors.csv")
    errors.loc[2] = ["HeadYaw", 0.0, 0.0, "D"]
    errors.to_csv(run / "joint_errors.csv", index=False)
    result = _check(run, gold)
    assert result.exit_code == 0, result.output
    [reported] = [line for line in result.output.splitlines() if "not compared" in line]
    assert sorted(reported.split(": ", 1)[1].split(", ")) == [
        "joint_errors.csv joint HeadYaw", "summary.json new_figure",
        "summary.json settings.modes.new_key"]
    # a count that appears inside a figure the golden run has is a change, not a new output
    summary["frames_by_mode"]["single"] = 2
    (run / "summary.json").write_text(json.dumps(summary))
    result = _check(run, gold)
    assert result.exit_code == 1
    assert "summary.json: frames_by_mode.single: only in the run (2)" in result.output
    # and what only the golden run has fails
    (gold / "summary.json").write_text(json.dumps({**summary, "golden_only": 1}))
    assert "summary.json: golden_only: figure missing from the run" in _check(run, gold).output


def test_changed_settings_come_first_and_values_are_plain(tmp_path):
    run = _run_folder(tmp_path / "run")
    gold = _run_folder(tmp_path / "gold")
    frames = pd.read_parquet(run / "frames.parquet")
    frames.loc[2, "valid"] = False
    frames["wbf"] = 0.5
    frames.to_parquet(run / "frames.parquet", index=False)
    summary = json.loads((run / "summary.json").read_text())
    summary["settings"]["modes"]["h0_m"] = 0.07
    (run / "summary.json").write_text(json.dumps(summary))
    result = _check(run, gold)
    assert result.exit_code == 1
    lines = result.output.strip().splitlines()
    assert lines[1] == ("  the run's settings differ (1); the differences after them may follow "
                        "from them")
    assert lines[2].startswith("  summary.json: settings.modes.h0_m moved by 0.02")
    assert "valid differs (tolerance 0) in 1 frame(s): 2 (first: True -> False)" in lines[3]
    assert "np." not in result.output


def test_a_csv_run_checks_against_its_parquet_golden(tmp_path):
    """The same session converted to CSV and renamed is the same session: its run matches."""
    from imitate_eval.ingest import read_session, write_session

    session = tmp_path / "renamed_take.csv"
    write_session(read_session(WAVE), session)
    result = invoke("map", session, "--out", tmp_path / "run")
    assert result.exit_code == 0, result.output
    result = _check(tmp_path / "run", REPO / "tests" / "golden" / "wave_short")
    assert result.exit_code == 0, result.output
    assert ("note: session file wave_short.parquet in the golden outputs, renamed_take.csv in "
            "the run; compared by content") in result.output


def test_a_run_folder_copied_is_checked_with_exit_0(tmp_path):
    run = _run_folder(tmp_path / "run")
    shutil.copytree(run, tmp_path / "gold")
    result = _check(run, tmp_path / "gold")
    assert result.exit_code == 0 and "matches the golden outputs" in result.output


# --------------------------------------------------------------------------- the newer readers
# Every attack class above, on node-kinect2 body frames, Azure Kinect offline_processor JSON and
# the Azure Kinect CSV export: each ends in one line that names the file, the place and the
# problem, exit 1, nothing written.

NODE_KINECT2 = KINECTRON.parent / "node_kinect2_frames.json"
AZURE_JSON = KINECTRON.parent / "azure_offline.json"
AZURE_CSV = KINECTRON.parent / "azure_bodies.csv"


def _node_field(data, key):
    return data[1]["bodies"][1], key, "frame 1: "


def _node_coordinate(data, key):
    return data[1]["bodies"][1]["joints"][5], "cameraY", "frame 1, joint ElbowLeft: cameraY "


def _node_floor(data, key):
    return data[1]["floorClipPlane"], "w", "frame 1: floorClipPlane.w "


def _azure_field(data, key):
    return data["frames"][1]["bodies"][0], key, "frame 1: "


def _azure_frame_field(data, key):
    return data["frames"][1], key, "frame 1: "


def _azure_coordinate(data, key):
    return data["frames"][1]["bodies"][0]["joint_positions"][6], 1, \
        "frame 1, body 7, joint ELBOW_LEFT: y "


#: (reader, fixture, extra arguments, where a value goes, what kind of value it is)
JSON_PLACES = [
    ("node-kinect2", NODE_KINECT2, ("--fps", "30"), _node_field, "trackingId", "id"),
    ("node-kinect2", NODE_KINECT2, ("--fps", "30"), _node_field, "leftHandState", "state"),
    ("node-kinect2", NODE_KINECT2, ("--fps", "30"), _node_coordinate, None, "coordinate"),
    ("node-kinect2", NODE_KINECT2, ("--fps", "30"), _node_floor, None, "coordinate"),
    ("azure-json", AZURE_JSON, (), _azure_field, "body_id", "id"),
    ("azure-json", AZURE_JSON, (), _azure_frame_field, "timestamp_usec", "id"),
    ("azure-json", AZURE_JSON, (), _azure_coordinate, None, "coordinate"),
]
#: hostile values and what the message says of each, by kind of value
HOSTILE_JSON = {
    "coordinate": [(float("inf"), "inf is not a finite number"), ("0.4", "'0.4' is not a number"),
                   (True, "True is not a number"), (2**70, "is outside"),
                   ([1.0], "(a JSON list) is not a number"),
                   ({"x": 1}, "(a JSON dict) is not a number")],
    "id": [(float("nan"), "nan is not a finite number"), (1.5, "1.5 is not a whole number"),
           (2**70, "1180591620717411303424 is outside"), (-1, "-1 is outside"),
           (False, "False is not a number"), ("abc", "'abc' is not a number")],
    "state": [(7, "7 is outside [0, 4]"), (2.5, "2.5 is not a whole number"),
              (float("inf"), "inf is not a finite number"), ("2", "'2' is not a number")],
}


@pytest.mark.parametrize("reader, fixture, extra, place, key, kind", JSON_PLACES,
                         ids=[f"{p[0]}-{p[3].__name__}-{p[4]}" for p in JSON_PLACES])
def test_hostile_numbers_in_the_newer_json_readers(tmp_path, reader, fixture, extra, place,
                                                   key, kind):
    for value, fragment in HOSTILE_JSON[kind]:
        data = json.loads(fixture.read_text())
        container, field, where = place(data, key)
        container[field] = value
        path = tmp_path / "r.json"
        path.write_text(json.dumps(data))  # inf and nan as Infinity and NaN, as JS writers do
        line = one_line_error(invoke("import", path, "--out", tmp_path / "s.parquet", *extra),
                              fragment)
        assert where in line, (reader, value, line)
        assert not (tmp_path / "s.parquet").exists()


@pytest.mark.parametrize("fixture, extra", [(NODE_KINECT2, ("--fps", "30")), (AZURE_JSON, ())],
                         ids=["node-kinect2", "azure-json"])
def test_damaged_json_documents(tmp_path, fixture, extra):
    text = fixture.read_text()
    path = tmp_path / "r.json"

    def error(content: str, *fragments: str) -> None:
        path.write_text(content)
        one_line_error(invoke("import", path, "--out", tmp_path / "s.parquet", *extra),
                       *fragments)
        assert not (tmp_path / "s.parquet").exists()

    error(text[: len(text) // 2], "not valid JSON:")  # truncated
    error("", "file is empty")
    error(" \n\t\n", "file is empty")
    error(text.replace('"bodies": [', '"bodies": [], "bodies": [', 1)
          .replace('"bodies":[', '"bodies":[],"bodies":[', 1),
          "key 'bodies' appears twice in one JSON object")
    error("[" * 100_000 + "]" * 100_000, "nested too deeply")
    # JSON's overflowing literal is read as infinity, then refused
    error(re.sub(r'("cameraY": |\[\s*)-?[0-9.]+', r"\g<1>1e400", text, count=1),
          "inf is not a finite number")


@pytest.mark.parametrize("cell, value, fragment", [
    # data row 1 is the chosen body's first frame, data row 2 the other body's (a text cell
    # anywhere is refused; the values of a body not imported are not used)
    (("PELVIS_X", 1), "nan", "data row 1, joint SpineBase: coordinates (nan,"),
    (("PELVIS_X", 1), "", "data row 1, joint SpineBase: coordinates (nan,"),
    (("PELVIS_X", 1), "inf", "data row 1, joint SpineBase: coordinates (-inf,"),
    (("PELVIS_X", 1), "1e400", "data row 1, joint SpineBase: coordinates (-inf,"),
    (("PELVIS_X", 2), "abc", "data row 2, column PELVIS_X: 'abc' is not a number"),
    (("PELVIS_X", 2), "true", "data row 2, column PELVIS_X: 'true' is not a number"),
    (("PELVIS_X", 1), "1e300", "data row 1, column SpineBase_x: -1e+297 m is beyond 100 m"),
    (("PELVIS_CONFIDENCE", 1), "nan", "data row 1, column PELVIS_CONFIDENCE: an empty cell is "
                                      "not an integer"),
    (("PELVIS_CONFIDENCE", 1), "9", "9 is not an Azure Kinect confidence level"),
    (("BodyID", 3), str(2**70), "data row 3, column BodyID: 1180591620717411303424 is beyond"),
    (("Time", 4), "-inf", "data row 4, column time_s: -inf is not a finite time"),
])
def test_hostile_cells_in_the_azure_csv(tmp_path, cell, value, fragment):
    rows = [line.split(",") for line in AZURE_CSV.read_text().splitlines()]
    column, row = cell
    rows[row][rows[0].index(column)] = value
    path = tmp_path / "a.csv"
    path.write_text("\n".join(",".join(r) for r in rows) + "\n")
    one_line_error(invoke("import", path, "--out", tmp_path / "s.parquet"), fragment)
    assert not (tmp_path / "s.parquet").exists()


def test_damaged_azure_csv_files(tmp_path):
    text = AZURE_CSV.read_text()
    lines = text.splitlines()
    path = tmp_path / "a.csv"

    def error(content: str, *fragments: str) -> None:
        path.write_text(content)
        one_line_error(invoke("import", path, "--out", tmp_path / "s.parquet"), *fragments)
        assert not (tmp_path / "s.parquet").exists()

    error(text[: len(text) - 200], "data row 4")  # the last row cut short
    error(lines[0] + "\n", "has a header but no data rows")
    error(lines[0] + ",PELVIS_Y\n" + "\n".join(line + ",1" for line in lines[1:]) + "\n",
          "header: column PELVIS_Y appears more than once")
    error("\n".join([lines[0], lines[1], lines[2] + ",7,7"]) + "\n",
          "not an Azure Kinect CSV (Error tokenizing data")
    error("\n".join([lines[0], lines[1] + ",7,7", lines[2]]) + "\n",
          f"data row 1: {len(lines[0].split(',')) + 2} fields, more than the header's")
    error("\n".join([lines[0]] + lines[1:2] * 3) + "\n", "data row 2: time_s 0.0 is not greater")
