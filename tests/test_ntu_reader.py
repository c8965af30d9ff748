"""The NTU RGB+D reader's two paths: plain files read fast, the same session as the general path.

``importers._read_plain_ntu_skeleton`` reads the files NTU writes (whole counts, single spaces,
decimal numbers) without pandas' ragged-table parse; anything else goes to the general path.
Every test compares against that general path (the plain path switched off): the same arrays,
bit for bit and dtype for dtype, or the same one-line error.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given

from hardening_helpers import NTU
from imitate_eval import importers
from imitate_eval.errors import ImportFormatError
from imitate_eval.synth import synthesize
from test_fuzz import FUZZ, damaged_lines

FIELDS = ("frame", "time_s", "points_m", "joint_state", "hand_state", "face_angles_rad",
          "truth_rad", "body_id", "floor_plane", "source")


def outcome(path: Path, body: int | None = None, *, plain: bool = True):
    """The session's fields, or the error's type and text, of reading ``path``; ``plain=False``
    with the plain path switched off (the general path only)."""
    fast = importers._read_plain_ntu_skeleton
    try:
        if not plain:
            importers._read_plain_ntu_skeleton = lambda path, body: None
        session = importers.read_ntu_skeleton(path, body=body)
    except ImportFormatError as exc:
        return f"{type(exc).__name__}: {exc}"
    finally:
        importers._read_plain_ntu_skeleton = fast
    return {name: getattr(session, name) for name in FIELDS}


def assert_same(got, expected) -> None:
    if isinstance(expected, str) or isinstance(got, str):
        assert got == expected
        return
    for name in FIELDS:
        a, b = got[name], expected[name]
        if isinstance(b, np.ndarray):
            assert a.dtype == b.dtype and a.shape == b.shape, name
            # bit for bit: NaN where NaN, and the sign of zeros
            assert a.tobytes() == b.tobytes(), name
        else:
            assert a == b, name


def two_body_take(path: Path, *, absent_frames=(), value_format: str = "{:.7g}") -> Path:
    """A synthetic wave as an NTU file: a second body (its points shifted by 1 m, fewer tracked
    joints) in every frame, the demonstrator missing from ``absent_frames``, two joints not
    tracked (written at 0 0 0), hand states varying, values written with ``value_format``."""
    session = synthesize("wave", "short", noise=True, duration_scale=0.1, seed=4).session
    lines = [str(session.n_frames)]
    for f in range(session.n_frames):
        bodies = [(72057594037931102, session.points_m[f] + 1.0, 11)]
        if f not in absent_frames:
            bodies.insert(0, (72057594037931101, session.points_m[f], 2))
        lines.append(str(len(bodies)))
        for body_id, points, untracked in bodies:
            lines += [f"{body_id} 0 1 {f % 5} 1 {(f + 2) % 5} 0 -0.0213 0.0512 2", "25"]
            for j, point in enumerate(points):
                state = 0 if j in (untracked, 21) else (1 if j == 7 else 2)
                x, y, z = (0.0, 0.0, 0.0) if state == 0 else point
                lines.append(" ".join(value_format.format(v) for v in (x, y, z)) +
                             f" 256.5 212.25 960 540 0.5 0 0 0.5 {state}")
    path.write_text("\n".join(lines) + "\n", encoding="ascii")
    return path


@pytest.mark.parametrize("body", [None, 0, 1, 72057594037931102])
def test_plain_files_take_the_fast_path_and_read_as_the_general_path(tmp_path, body):
    files = [two_body_take(tmp_path / "a.skeleton", absent_frames=(0, 5, 6)),
             # small values written with exponents (1e-05 and the like)
             two_body_take(tmp_path / "b.skeleton", value_format="{:.6e}")]
    for path in files:
        assert importers._read_plain_ntu_skeleton(path, body) is not None, path
        assert_same(outcome(path, body), outcome(path, body, plain=False))


def test_the_fast_path_reads_the_values_written(tmp_path):
    """An independent check of the numbers: a body line and a joint line as Python reads them."""
    path = two_body_take(tmp_path / "a.skeleton", absent_frames=(0,))
    session = importers._read_plain_ntu_skeleton(path, 72057594037931101)
    lines = path.read_text().splitlines()
    # frame 0 holds the other body only (lines 1-28); frame 1's count is line 29 (0-based)
    assert lines[29] == "2" and lines[30].startswith("72057594037931101 ")
    assert session.body_id == 72057594037931101
    assert np.isnan(session.points_m[0]).all() and (session.joint_state[0] == 0).all()
    assert session.hand_state[0].tolist() == [1, 1]   # absent: not tracked
    values = lines[32].split()
    assert session.points_m[1, 0].tolist() == [float(v) for v in values[:3]]
    assert session.joint_state[1, 0] == int(values[11])
    assert session.hand_state[1].tolist() == [int(lines[30].split()[3]),
                                              int(lines[30].split()[5])]


def _replace_value(text: str, old: str, new: str) -> str:
    assert old in text
    return text.replace(old, new, 1)


#: Files that are not plain, made from the fixture: each must go to the general path.
NOT_PLAIN = {
    "the fixture as it is": lambda t: t,   # it has -1.73472e-17: an exponent of 9 or more
    "tabs": lambda t: t.replace(" ", "\t", 3),
    "crlf": lambda t: t.replace("\n", "\r\n"),
    "double space": lambda t: t.replace(" ", "  ", 1),
    "leading space": lambda t: " " + t,
    "trailing space": lambda t: t.replace("\n", " \n", 1),
    "byte order mark": lambda t: "\ufeff" + t,
    "nan": lambda t: _replace_value(t, "0.55 0.5 3.5", "nan 0.5 3.5"),
    "16 characters": lambda t: _replace_value(t, "0.55 0.5 3.5", "0.55000000000001 0.5 3.5"),
    "large exponent": lambda t: _replace_value(t, "0.55 0.5 3.5", "5.5e-09 0.5 3.5"),
    "negative zero": lambda t: _replace_value(t, "0.55 0.5 3.5", "-0 0.5 3.5"),
    "hand state 2.0": lambda t: _replace_value(t, "0 1 0 1 0 0", "0 1 2.0 1 0 0"),
    "count 025": lambda t: t.replace("\n25\n", "\n025\n", 1),
    "state 3": lambda t: _replace_value(t, "1 0 0 0 2\n", "1 0 0 0 3\n"),
    "extra line": lambda t: t + "1\n",
    "a value short": lambda t: _replace_value(t, " 1 0 0 0 2\n", " 1 0 0 2\n"),
}


@pytest.mark.parametrize("name", sorted(NOT_PLAIN))
def test_files_that_are_not_plain_take_the_general_path(tmp_path, name):
    path = tmp_path / "n.skeleton"
    path.write_bytes(NOT_PLAIN[name](NTU.read_text()).encode("utf-8"))
    assert importers._read_plain_ntu_skeleton(path, None) is None
    assert_same(outcome(path), outcome(path, plain=False))


#: The fixture made plain (its two tiny values with an exponent of -5 instead of -17), so that
#: damage that keeps a file plain (lines dropped, doubled or cut, numbers swapped) reaches the
#: plain path's own checks.
PLAIN_NTU_LINES = NTU.read_text().replace("e-17", "e-05").splitlines()


def test_the_fuzzed_file_is_plain(tmp_path):
    path = tmp_path / "n.skeleton"
    path.write_text("\n".join(PLAIN_NTU_LINES) + "\n")
    assert importers._read_plain_ntu_skeleton(path, None) is not None


@FUZZ
@given(data=damaged_lines(PLAIN_NTU_LINES, None))
def test_damaged_files_read_as_the_general_path_reads_them(data):
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "n.skeleton"
        path.write_bytes(data)
        assert_same(outcome(path), outcome(path, plain=False))
