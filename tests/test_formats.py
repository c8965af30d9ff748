"""Formats told apart by content (importers.detect_format): every fixture read the same under
another suffix, and a file of no known format named as such, with the formats tried."""

from __future__ import annotations

import gzip
import shutil
from pathlib import Path

import numpy as np
import pytest

from hardening_helpers import WAVE, import_error, invoke, one_line_error
from imitate_eval.errors import SessionInputError
from imitate_eval.importers import FORMATS, detect_format, import_recording
from imitate_eval.ingest import read_session, write_session

FIXTURES = Path(__file__).resolve().parent / "fixtures"
CASES = [  # fixture, its format, what reading it needs
    ("ntu_two_bodies.skeleton", "ntu", {}),
    ("kinectreader_small.csv", "kinectreader", {}),
    ("kinectron_small.json", "json", {}),
    ("node_kinect2_frames.json", "json", {"fps": 30}),
    ("azure_offline.json", "json", {}),
    ("azure_bodies.csv", "azure-csv", {}),
]
FIELDS = ("frame", "time_s", "points_m", "joint_state", "hand_state", "floor_plane", "body_id")


def same_session(a, b) -> None:
    for name in FIELDS:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


@pytest.mark.parametrize("name, fmt, kwargs", CASES, ids=[c[0] for c in CASES])
@pytest.mark.parametrize("suffix", [".skeleton", ".json", ".csv", ".csv.gz"])
def test_each_format_is_read_by_its_content_whatever_the_suffix(tmp_path, name, fmt, kwargs,
                                                               suffix):
    source = FIXTURES / name
    renamed = tmp_path / f"recording{suffix}"
    if suffix == ".csv.gz" and fmt == "ntu":
        renamed.write_bytes(gzip.compress(source.read_bytes()))
        assert import_error(renamed).endswith("an NTU RGB+D recording compressed as .csv.gz: "
                                              "unpack it (gunzip) and name it .skeleton")
        return
    if suffix == ".csv.gz":
        renamed.write_bytes(gzip.compress(source.read_bytes()))
    else:
        shutil.copyfile(source, renamed)
    assert detect_format(renamed) == fmt
    same_session(import_recording(renamed, **kwargs), import_recording(source, **kwargs))
    same_session(read_session(renamed, **kwargs), import_recording(source, **kwargs))


@pytest.mark.parametrize("suffix", [".csv", ".json", ".skeleton", ".parquet"])
def test_a_session_is_a_session_whatever_the_suffix(tmp_path, suffix):
    session = read_session(WAVE)
    written = write_session(session, tmp_path / ("s.parquet" if suffix == ".parquet"
                                                 else "s.csv"))
    renamed = written.rename(tmp_path / f"session{suffix}")
    assert detect_format(renamed) == ("session-parquet" if suffix == ".parquet"
                                      else "session-csv")
    same_session(read_session(renamed), session)
    assert "in the wide format needs no import (map reads it as it is)" in import_error(renamed)


@pytest.mark.parametrize("name, text", [
    ("motion.json", "HIERARCHY\nROOT Hips\n"),
    ("table.csv", "a,b,c\n1,2,3\n"),
    ("notes.skeleton", "hello world\n"),
    ("quoted.json", '"just a string"\n'),
])
def test_a_file_of_no_known_format_says_which_were_tried(tmp_path, name, text):
    path = tmp_path / name
    path.write_text(text)
    message = import_error(path)
    assert "looks like none of the formats read here (tried: " in message
    for label in FORMATS.values():
        assert label in message
    first = text.splitlines()[0]
    assert message.endswith(f"; its first line is {first!r}")
    with pytest.raises(SessionInputError, match="looks like none of the formats"):
        read_session(path)
    one_line_error(invoke("map", path, "--out", tmp_path / "run"), "tried: session CSV")
    assert not (tmp_path / "run").exists()


def test_a_parquet_file_of_text_is_left_to_the_parquet_reader(tmp_path):
    path = tmp_path / "garbage.parquet"
    path.write_text("frame,time_s\n1,2\n")
    assert detect_format(path) == "session-parquet"
    path.write_bytes(b"\x00\x01 binary")
    assert detect_format(path) == "session-parquet"
    shutil.copyfile(FIXTURES / "azure_offline.json", path)  # an importable format wins
    assert detect_format(path) == "json"


def test_binary_and_empty_files_are_named_so(tmp_path):
    path = tmp_path / "b.json"
    path.write_bytes(bytes(range(256)))
    assert import_error(path).endswith("binary content: not a text file")
    path.write_text("  \n\n")
    assert import_error(path).endswith("file is empty")
