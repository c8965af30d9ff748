"""Importers: real Kinect v2 recordings in other formats turned into a :class:`Session`.

* NTU RGB+D ``.skeleton``: whitespace-separated text, 30 fps, no timestamps, up to two bodies per
  frame, each with its hand states and 25 joints ``x y z depthX depthY colorX colorY
  orientationW orientationX orientationY orientationZ trackingState``.
* Microsoft KinectReader CSV (LabanotationSuite): no header, one line per frame: a timestamp in
  100-ns ticks and 25 x (X, Y, Z, trackingState), then a trailing comma; one body.
* Kinectron JSON: a list of body records, each with ``record_timestamp`` (ms), ``trackingId``,
  ``leftHandState``/``rightHandState`` and ``joints[25]`` with ``cameraX/Y/Z``; no per-joint
  tracking state.

All three give camera-space metres in Kinect SDK 2.0 joint order, which the session keeps
unchanged. Every imported table goes through the same checks as a session file
(:func:`imitate_eval.ingest.session_from_frame`). Rows in messages: ``line N`` (1-based) for
KinectReader, ``frame N`` (the session's ``frame`` value, 0-based as in the file) for NTU and
Kinectron. ``docs/session-format.md`` documents every choice made here.
"""

from __future__ import annotations

import io
import json
import math
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from .errors import ImportFormatError
from .ingest import (
    COORDINATE_COLUMNS,
    COORDINATE_LIMIT_M,
    HAND_COLUMNS,
    STATE_COLUMNS,
    brief,
    check_input_file,
    check_session_values,
    file_kind,
    first_text_line,
    session_from_frame,
    utf8_error,
)
from .session import DEFAULT_FPS, Session, make_session
from .skeleton import KINECT_JOINTS, N_JOINTS, HandState, TrackingState

#: KinectReader timestamps count hundred-nanosecond units (10,000,000 per second).
KINECTREADER_TICKS_PER_S = 10_000_000
KINECTREADER_FIELDS = 1 + 4 * N_JOINTS  # timestamp, then X, Y, Z, state per joint
#: Kinectron's ``record_timestamp`` is in milliseconds since the recording started.
KINECTRON_MS_PER_S = 1000.0
#: NTU RGB+D is recorded at the Kinect v2's 30 frames per second and stores no timestamps.
NTU_FPS = DEFAULT_FPS

_NTU_BODY_FIELDS = 10   # bodyID clippedEdges handLeftConfidence handLeftState ... trackingState
_NTU_JOINT_FIELDS = 12  # x y z depthX depthY colorX colorY orientationWXYZ trackingState
_NTU_BODY_BLOCK = 2 + N_JOINTS  # body line, the line "25", 25 joint lines
#: Body ids are stored as int64 (Kinect tracking ids are 64-bit; real ones stay below 2**63).
BODY_ID_LIMIT = 2**63 - 1


def import_recording(path: str | Path, body: int | None = None) -> Session:
    """Read a recording in a real non-session format as a :class:`Session`.

    Args:
        path: NTU ``.skeleton``, KinectReader ``.csv`` / ``.csv.gz`` or Kinectron ``.json``.
        body: the body to keep. NTU and Kinectron: a body ID (NTU ``bodyID``, Kinectron
            ``trackingId``) or, if no body has that ID, an index into the bodies in order of
            first appearance. Without it, the body with the most tracked joints over the
            recording (ties: the first to appear). KinectReader holds one body: only 0 or None.

    Raises:
        ImportFormatError: one line naming the file, line/frame and the problem.
    """
    path = Path(path)
    kind = file_kind(path)
    if kind not in (".skeleton", ".json", ".csv", ".csv.gz"):
        raise ImportFormatError(
            f"unsupported recording type {''.join(path.suffixes) or '(no suffix)'!r}; expected "
            f"an NTU .skeleton, a KinectReader .csv or a Kinectron .json", path=path)
    check_input_file(path, ImportFormatError)
    if kind == ".skeleton":
        return read_ntu_skeleton(path, body=body)
    if kind == ".json":
        return read_kinectron(path, body=body)
    first_line = first_text_line(path, kind, ImportFormatError)
    if not looks_like_kinectreader(first_line):
        raise ImportFormatError(
            "not a KinectReader CSV (its first line should be a timestamp and 100 numbers "
            "ending in a comma, with no header); a session CSV in the wide format needs no "
            "import", path=path)
    return read_kinectreader(path, body=body)


def _wide_table(points_m: np.ndarray, joint_state: np.ndarray | None = None,
                **columns: np.ndarray) -> pd.DataFrame:
    """A wide-format table from ``(n, 25, 3)`` points, ``(n, 25)`` states and extra columns."""
    n = points_m.shape[0]
    data = dict(columns)
    data.update(zip(COORDINATE_COLUMNS, points_m.reshape(n, 3 * N_JOINTS).T, strict=True))
    if joint_state is not None:
        data.update(zip(STATE_COLUMNS, joint_state.T, strict=True))
    return pd.DataFrame(data)


def read_json(path: Path) -> Any:
    """The parsed content of a JSON recording; one-line errors for text that is not UTF-8, is
    not JSON or is nested too deeply to parse."""
    try:
        with path.open("rb") as fh:
            return json.loads(fh.read())
    except UnicodeDecodeError:
        raise utf8_error(path, ".json", ImportFormatError) from None
    except json.JSONDecodeError as exc:
        raise ImportFormatError(f"not valid JSON: {exc.msg} (line {exc.lineno}, column "
                                f"{exc.colno})", path=path) from None
    except RecursionError:
        raise ImportFormatError("not readable JSON: nested too deeply", path=path) from None
    except OSError as exc:
        raise ImportFormatError(f"cannot be read ({exc.strerror})", path=path) from None


def _shown(value: Any) -> str:
    text = repr(value) if isinstance(value, str | int | float | bool | None) \
        else f"(a JSON {type(value).__name__})"
    return text if len(text) <= 40 else text[:37] + "..."


def checked_number(value: Any, name: str, where: str, path: Path, *, whole: bool = False,
                   low: float | None = None, high: float | None = None,
                   digits_ok: bool = False) -> int | float:
    """A value of a recording that must be a number, checked; an ImportFormatError otherwise.

    Refused: booleans, text (even "1.5": the formats write numbers; with ``digits_ok`` a string
    of decimal digits is a whole number, as JavaScript writers store 64-bit ids), NaN and
    infinities, a fraction where ``whole``, and values outside ``[low, high]``. ``where`` and
    ``name`` place the value in the message (``frame 3: trackingId inf is not a finite
    number``). Whole numbers come back as ``int`` (exact beyond 2**53), others as ``float``.
    """
    if digits_ok and isinstance(value, str) and value.isascii() and value.isdigit() \
            and len(value) <= 40:
        value = int(value)
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ImportFormatError(f"{where}: {name} {_shown(value)} is not a number", path=path)
    if isinstance(value, float | np.floating):
        if not math.isfinite(value):
            raise ImportFormatError(f"{where}: {name} {value} is not a finite number", path=path)
        if whole:
            if not float(value).is_integer() or abs(value) > 2**53:
                raise ImportFormatError(f"{where}: {name} {_shown(value)} is not a whole number "
                                        f"(or beyond 2**53, where floats skip integers)",
                                        path=path)
            value = int(value)
    if whole:
        value = int(value)
    if (low is not None and value < low) or (high is not None and value > high):
        raise ImportFormatError(f"{where}: {name} {_shown(value)} is outside "
                                f"[{low:g}, {high:g}]", path=path)
    return value


def choose_body(ids: Sequence[int], tracked_joints: Sequence[int], body: int | None,
                path: Path, id_name: str) -> int:
    """Index into ``ids`` (bodies in order of first appearance) of the body to keep."""
    if not ids:
        raise ImportFormatError("no body in any frame", path=path)
    if body is None:
        return int(np.argmax(tracked_joints))  # argmax takes the first of equal counts
    if body in ids:
        return list(ids).index(body)
    if 0 <= body < len(ids):
        return body
    listed = ", ".join(str(i) for i in ids)
    raise ImportFormatError(f"--body {body}: no body with that {id_name} or index (bodies: "
                            f"{listed}; indices 0..{len(ids) - 1})", path=path)


# ---------------------------------------------------------------------------------------------
# KinectReader CSV


def looks_like_kinectreader(first_line: str) -> bool:
    """Whether a CSV's first line is a KinectReader frame: integer ticks, 100 more fields and
    the trailing comma (tolerated if absent), no header."""
    fields = first_line.strip().split(",")
    if fields and fields[-1].strip() == "":
        fields = fields[:-1]
    return len(fields) == KINECTREADER_FIELDS and fields[0].strip().isdigit()


def _kinectreader_field(k: int) -> str:
    if k == 0:
        return "timestamp"
    j, c = divmod(k - 1, 4)
    return f"{KINECT_JOINTS[j]} {('X', 'Y', 'Z', 'trackingState')[c]}"


def read_kinectreader(path: str | Path, body: int | None = None) -> Session:
    """Read a Microsoft KinectReader CSV (LabanotationSuite's Kinect body data format).

    Frames are numbered 0.. in line order; ``time_s`` is the timestamp minus the first line's,
    in seconds (ticks / 10^7). No hand states (0, unknown) and no body id are recorded.
    """
    path = Path(path)
    if body not in (None, 0):
        raise ImportFormatError(f"--body {body}: a KinectReader recording holds one body "
                                f"(index 0)", path=path)
    check_input_file(path, ImportFormatError)
    kind = file_kind(path)
    first_text_line(path, kind or ".csv", ImportFormatError)  # binary or empty content
    width = KINECTREADER_FIELDS + 1  # the trailing comma opens one empty field
    try:
        raw = pd.read_csv(path, header=None, names=range(width), skip_blank_lines=False,
                          compression="gzip" if kind == ".csv.gz" else None, low_memory=False)
    except pd.errors.ParserError as exc:
        found = re.search(r"Expected \d+ fields in line (\d+), saw (\d+)", str(exc))
        detail = (f"line {found[1]}: {int(found[2]) - 1} fields, expected "
                  f"{KINECTREADER_FIELDS} and a trailing comma" if found else brief(exc))
        raise ImportFormatError(f"not a KinectReader CSV ({detail})", path=path) from None
    except UnicodeDecodeError:
        raise utf8_error(path, kind or ".csv", ImportFormatError) from None
    except (pd.errors.EmptyDataError, ValueError, OverflowError) as exc:
        raise ImportFormatError(f"not a KinectReader CSV ({brief(exc)})", path=path) from None

    def line(position: int) -> str:
        return f"line {position + 1}"

    empty = raw.iloc[:, :KINECTREADER_FIELDS].isna().to_numpy()
    if empty.any():
        i, k = np.argwhere(empty)[0]
        what = ("is blank" if empty[i].all() else
                f"field {k + 1} ({_kinectreader_field(int(k))}) is empty or missing")
        raise ImportFormatError(f"{line(int(i))}: {what}; a KinectReader frame has "
                                f"{KINECTREADER_FIELDS} fields and a trailing comma", path=path)
    extra = raw[KINECTREADER_FIELDS].notna().to_numpy()
    if extra.any():
        raise ImportFormatError(f"{line(int(np.argmax(extra)))}: field "
                                f"{KINECTREADER_FIELDS + 1} should be empty (the trailing "
                                f"comma)", path=path)
    if raw[0].dtype.kind == "i" and (raw[0] >= 0).all():
        ticks = raw[0].to_numpy(np.int64)
    else:  # text, or unsigned values that int64 would wrap round
        text_ticks = raw[0].astype(str).str.strip()
        bad = ~text_ticks.str.fullmatch(r"\d+").to_numpy(dtype=bool)
        if bad.any():
            i = int(np.argmax(bad))
            raise ImportFormatError(f"{line(i)}: timestamp {raw[0].iloc[i]!r} is not a whole "
                                    f"number of 100-ns ticks", path=path)
        digits = text_ticks.str.lstrip("0").replace("", "0")
        length = digits.str.len().to_numpy()
        big = (length > 19) | ((length == 19) & (digits > str(2**63 - 1)).to_numpy(dtype=bool))
        if big.any():
            i = int(np.argmax(big))
            raise ImportFormatError(f"{line(i)}: timestamp {digits.iloc[i][:30]} is beyond "
                                    f"2**63 - 1 ticks", path=path)
        ticks = digits.astype(np.int64).to_numpy()
    later = np.flatnonzero(np.diff(ticks) <= 0)
    if later.size:
        i = int(later[0]) + 1
        raise ImportFormatError(f"{line(i)}: timestamp {ticks[i]} is not after {ticks[i - 1]} "
                                f"of {line(i - 1)}", path=path)
    names = [f"{joint}_{suffix}" for joint in KINECT_JOINTS
             for suffix in ("x", "y", "z", "state")]
    timing = pd.DataFrame({"frame": np.arange(len(raw), dtype=np.int64),
                           "time_s": (ticks - ticks[0]) / KINECTREADER_TICKS_PER_S})
    table = pd.concat([timing, raw.iloc[:, 1:KINECTREADER_FIELDS].set_axis(names, axis=1)],
                      axis=1)
    return session_from_frame(table, path, where=line, error=ImportFormatError,
                              time_column="timestamp (100-ns ticks)")


# ---------------------------------------------------------------------------------------------
# NTU RGB+D .skeleton


def read_ntu_skeleton(path: str | Path, body: int | None = None) -> Session:
    """Read an NTU RGB+D ``.skeleton`` file.

    One session row per file frame (0-based ``frame``, ``time_s`` = frame / 30). In frames
    where the chosen body is absent, its joints are NaN with state 0 and its hands state 1
    (not tracked): rows are never dropped. Hand states come from the body line;
    ``body_id`` is the NTU ``bodyID``.
    """
    path = Path(path)
    check_input_file(path, ImportFormatError)
    first_text_line(path, ".skeleton", ImportFormatError)  # binary or blank content
    plain = _read_plain_ntu_skeleton(path, body)
    if plain is not None:
        return plain
    try:
        # Column 0 holds counts, 17-digit body IDs (beyond float precision) and joint x: text.
        # Only a missing value is NA: a "nan" token is a value (its column is then read as
        # text and converted below), so that it counts in the line's number of values.
        raw = pd.read_csv(path, sep=r"\s+", header=None, names=range(_NTU_JOINT_FIELDS),
                          dtype={0: str}, keep_default_na=False, na_values=[""],
                          skip_blank_lines=False, low_memory=False)
    except pd.errors.ParserError as exc:
        found = re.search(r"Expected \d+ fields in line (\d+), saw (\d+)", str(exc))
        detail = (f"line {found[1]}: {found[2]} values, at most {_NTU_JOINT_FIELDS} expected"
                  if found else brief(exc))
        raise ImportFormatError(f"not an NTU .skeleton file ({detail})", path=path) from None
    except UnicodeDecodeError:
        raise utf8_error(path, ".skeleton", ImportFormatError) from None
    except (pd.errors.EmptyDataError, ValueError, OverflowError) as exc:
        raise ImportFormatError(f"not an NTU .skeleton file ({brief(exc)})", path=path) from None
    n_values = raw.notna().sum(axis=1).to_numpy()
    while len(n_values) and n_values[-1] == 0:  # blank lines at the end are harmless
        n_values = n_values[:-1]
    # Counts and joint x as numbers (body IDs, beyond 2**53, are read from the text below).
    first_numbers = pd.to_numeric(raw[0], errors="coerce").to_numpy(np.float64, na_value=np.nan)
    n_lines = len(n_values)

    def count(row: int, what: str) -> int:
        if row >= n_lines:
            raise ImportFormatError(f"the file ends at line {n_lines} where {what} was due",
                                    path=path)
        value = first_numbers[row]
        if n_values[row] != 1 or not (np.isfinite(value) and value >= 0
                                      and value == np.floor(value)):
            shown = " ".join(str(v) for v in raw.iloc[row].dropna())[:60]
            raise ImportFormatError(f"line {row + 1}: expected {what} (one whole number), "
                                    f"found {shown!r}", path=path)
        return int(value)

    n_frames = count(0, "the number of frames")
    if n_frames == 0:
        raise ImportFormatError("the file holds 0 frames", path=path)
    block_frame: list[int] = []
    block_row: list[int] = []  # row of each body line
    row = 1
    for f in range(n_frames):
        n_bodies = count(row, f"the number of bodies of frame {f}")
        row += 1
        for _ in range(n_bodies):
            if row >= n_lines:
                raise ImportFormatError(f"the file ends at line {n_lines} inside frame {f}",
                                        path=path)
            n_joints = count(row + 1, f"the joint count of a body in frame {f}")
            if n_joints != N_JOINTS:
                raise ImportFormatError(f"line {row + 2}: {n_joints} joints in a body of "
                                        f"frame {f}; Kinect v2 bodies have {N_JOINTS}",
                                        path=path)
            if row + _NTU_BODY_BLOCK > n_lines:
                raise ImportFormatError(f"the file ends at line {n_lines} inside a body of "
                                        f"frame {f}", path=path)
            block_frame.append(f)
            block_row.append(row)
            row += _NTU_BODY_BLOCK
    if row < n_lines:
        raise ImportFormatError(f"line {row + 1}: more lines after the last of the {n_frames} "
                                f"frames the header announces", path=path)

    body_rows = np.asarray(block_row, dtype=np.int64)
    joint_rows = body_rows[:, None] + 2 + np.arange(N_JOINTS)  # (n_blocks, 25)
    bad = np.flatnonzero(n_values[body_rows] != _NTU_BODY_FIELDS)
    if bad.size:
        r = body_rows[bad[0]]
        raise ImportFormatError(f"line {r + 1}: a body line needs {_NTU_BODY_FIELDS} values "
                                f"(bodyID ... trackingState), found {n_values[r]}", path=path)
    bad = n_values[joint_rows] != _NTU_JOINT_FIELDS
    if bad.any():
        r = joint_rows[tuple(np.argwhere(bad)[0])]
        raise ImportFormatError(f"line {r + 1}: a joint line needs {_NTU_JOINT_FIELDS} values, "
                                f"found {n_values[r]}", path=path)

    ids = []
    for r, text in zip(body_rows, raw[0].iloc[body_rows], strict=True):
        if not text.isdigit() or int(text) >= 2**63:
            raise ImportFormatError(f"line {r + 1}: bodyID {text!r} is not a whole number "
                                    f"below 2**63", path=path)
        ids.append(int(text))
    body_ids = np.asarray(ids, dtype=np.int64)
    frames = np.asarray(block_frame, dtype=np.int64)
    pairs, counts = np.unique(np.stack([frames, body_ids], axis=1), axis=0,
                              return_counts=True)
    if (counts > 1).any():
        f, repeated = pairs[np.argmax(counts > 1)]
        raise ImportFormatError(f"frame {f}: bodyID {repeated} appears twice", path=path)
    numbers = _ntu_numbers(raw, first_numbers, joint_rows, body_rows, path)
    joints = numbers["joints"]  # (n_blocks, 25, 12)
    state_values = joints[:, :, 11]
    present = list(dict.fromkeys(body_ids.tolist()))
    tracked = [int((state_values[body_ids == b] == TrackingState.TRACKED).sum()) for b in present]
    chosen = present[choose_body(present, tracked, body, path, "bodyID")]
    mine = np.flatnonzero(body_ids == chosen)

    points_m = np.full((n_frames, N_JOINTS, 3), np.nan)
    joint_state = np.full((n_frames, N_JOINTS), float(TrackingState.NOT_TRACKED))
    hands = np.full((n_frames, 2), float(HandState.NOT_TRACKED))
    points_m[frames[mine]] = joints[mine, :, :3]
    joint_state[frames[mine]] = state_values[mine]
    hands[frames[mine]] = numbers["hands"][mine]
    table = _wide_table(points_m, joint_state, frame=np.arange(n_frames, dtype=np.int64),
                        **dict(zip(HAND_COLUMNS, hands.T, strict=True)),
                        body_id=np.full(n_frames, chosen, dtype=np.int64))
    return session_from_frame(table, path, where=lambda i: f"frame {i}",
                              error=ImportFormatError)


#: Bytes of a plain NTU file (:func:`_read_plain_ntu_skeleton`): ASCII digits, signs, points,
#: exponents, single spaces and newlines.
_NTU_PLAIN_BYTES = b"0123456789+-.eE \n"
#: The longest value of a plain file's joint lines (characters), and the exponents it may not
#: have (9 or more, e.g. ``1e-09``). Within both, a value has at most 15 significant digits and
#: its power of ten is exact in a double, so that pandas' reader (digits times or over a power
#: of ten) rounds it correctly whatever the column's type, as in the general path.
_NTU_PLAIN_VALUE_CHARS = 15
_NTU_LARGE_EXPONENT = re.compile(rb"e[+-]?0*(?:9|[1-9][0-9])")
_VALUE_BYTES_AS_X = bytes(c if c in b" \n" else ord("x") for c in range(256))
_HAND_STATE_TOKENS = frozenset("01234")


def _read_plain_ntu_skeleton(path: Path, body: int | None) -> Session | None:
    """The session of a plainly written NTU file, read fast; None for any other file.

    NTU RGB+D writes its files plainly: whole counts, one space between values, decimal
    numbers. The general path below reads a file as one ragged table and converts it column by
    column (pandas), which costs some 30 ms for a 3-s take: most of a batch session's reading
    time. Here the counts and body lines (a few hundred) are walked in Python, and only the
    joint lines, all of 12 values, go through pandas' compiled reader as one table; the
    checks are those of the general path, array by array. Whatever is not plain (other
    whitespace, text, ``nan``, a malformed count or block, a value the session checks would
    refuse, a negative zero, a value of 16 characters or more, an exponent of 9 or more)
    returns None, and the general path reads the file: it gives the same session for a plain
    file, to the last bit, and names the first problem of any other.
    """
    try:
        data = path.read_bytes()
    except OSError:
        return None
    if data.translate(None, _NTU_PLAIN_BYTES) or b"  " in data or b" \n" in data \
            or b"\n " in data or data.startswith(b" "):
        return None
    lines = data.decode("ascii").split("\n")
    while lines and not lines[-1]:
        lines.pop()
    n_lines = len(lines)
    if not n_lines or not lines[0].isdigit() or int(lines[0]) == 0:
        return None
    n_frames = int(lines[0])
    block_frame: list[int] = []
    body_lines: list[list[str]] = []
    joint_lines: list[str] = []
    row = 1
    for f in range(n_frames):
        if row >= n_lines or not lines[row].isdigit():
            return None
        n_bodies = int(lines[row])
        row += 1
        for _ in range(n_bodies):
            if row + _NTU_BODY_BLOCK > n_lines or lines[row + 1] != str(N_JOINTS):
                return None
            values = lines[row].split(" ")
            if (len(values) != _NTU_BODY_FIELDS or not values[0].isdigit()
                    or int(values[0]) >= 2**63 or values[3] not in _HAND_STATE_TOKENS
                    or values[5] not in _HAND_STATE_TOKENS):
                return None
            block_frame.append(f)
            body_lines.append(values)
            joint_lines += lines[row + 2:row + _NTU_BODY_BLOCK]
            row += _NTU_BODY_BLOCK
    joint_text = "\n".join(joint_lines).encode("ascii")
    if row != n_lines or not block_frame or not _plain_numbers(joint_text):
        return None
    try:
        # pandas' compiled reader, as below, on the joint lines alone: every line must have
        # the same number of values, each a number.
        values = pd.read_csv(io.BytesIO(joint_text), sep=" ",
                             header=None, dtype=np.float64, na_filter=False,
                             engine="c").to_numpy()
    except (ValueError, pd.errors.ParserError):
        return None
    if values.shape != (len(joint_lines), _NTU_JOINT_FIELDS) or (
            (values == 0.0) & np.signbit(values)).any():
        return None
    joints = values.reshape(len(block_frame), N_JOINTS, _NTU_JOINT_FIELDS)
    state_values = joints[:, :, 11]
    if not np.isin(state_values, [int(s) for s in TrackingState]).all():
        return None
    frames = np.asarray(block_frame, dtype=np.int64)
    body_ids = np.array([int(v[0]) for v in body_lines], dtype=np.int64)
    if len(set(zip(block_frame, body_ids.tolist(), strict=True))) != len(block_frame):
        return None  # a body twice in a frame
    present = list(dict.fromkeys(body_ids.tolist()))
    tracked = [int((state_values[body_ids == b] == TrackingState.TRACKED).sum()) for b in present]
    chosen = present[choose_body(present, tracked, body, path, "bodyID")]
    mine = np.flatnonzero(body_ids == chosen)
    points_m = np.full((n_frames, N_JOINTS, 3), np.nan)
    joint_state = np.full((n_frames, N_JOINTS), TrackingState.NOT_TRACKED, dtype=np.int8)
    hand_state = np.full((n_frames, 2), HandState.NOT_TRACKED, dtype=np.int8)
    points_m[frames[mine]] = joints[mine, :, :3]
    joint_state[frames[mine]] = state_values[mine]
    hand_state[frames[mine]] = [(int(body_lines[k][3]), int(body_lines[k][5])) for k in mine]
    session = make_session(points_m, source=path, frame=np.arange(n_frames, dtype=np.int64),
                           joint_state=joint_state, hand_state=hand_state, body_id=int(chosen))
    check_session_values(session, lambda i: f"frame {i}", np.arange(n_frames),
                         ImportFormatError, time_column=None)
    return session


def _plain_numbers(data: bytes) -> bool:
    """Whether no value of ``data`` (plain text: values between single spaces or newlines) is
    longer than _NTU_PLAIN_VALUE_CHARS or has a large exponent (_NTU_LARGE_EXPONENT)."""
    # Every byte of a value as "x": a value too long is a run of x (a substring search in C).
    if b"x" * (_NTU_PLAIN_VALUE_CHARS + 1) in data.translate(_VALUE_BYTES_AS_X):
        return False
    data = data.lower()
    at = data.find(b"e")
    while at >= 0:       # exponents are rare (values below 1e-4 in NTU's %g-style output)
        if _NTU_LARGE_EXPONENT.match(data, at):
            return False
        at = data.find(b"e", at + 1)
    return True


def _ntu_numbers(raw: pd.DataFrame, first_numbers: np.ndarray, joint_rows: np.ndarray,
                 body_rows: np.ndarray, path: Path) -> dict[str, np.ndarray]:
    """Joint values ``(n_blocks, 25, 12)`` and hand states ``(n_blocks, 2)`` as floats."""

    def numbers_of(c: int, rows: np.ndarray, what: str) -> np.ndarray:
        """Column c of the given lines as floats; the first that is no number is an error
        (``what`` names the value, with ``{text}`` where its text goes)."""
        numbers = (first_numbers[rows] if c == 0 else pd.to_numeric(
            raw[c].iloc[rows], errors="coerce").to_numpy(np.float64, na_value=np.nan))
        bad = np.isnan(numbers)
        if bad.any() and not pd.api.types.is_float_dtype(raw[c]):
            # "nan" is a value (a missing coordinate, checked later with the joint's state)
            text = raw[c].iloc[rows].astype(str).str.strip().str.lower()
            bad &= ~text.isin(("nan", "+nan", "-nan")).to_numpy()
        bad = np.flatnonzero(bad)
        if bad.size:
            r = rows[bad[0]]
            text = what.format(text=repr(raw[c].iloc[r]))
            raise ImportFormatError(f"line {r + 1}: {text} is not a number", path=path)
        return numbers

    flat_rows = joint_rows.ravel()
    values = np.empty((len(flat_rows), _NTU_JOINT_FIELDS))
    for c in range(_NTU_JOINT_FIELDS):
        values[:, c] = numbers_of(c, flat_rows, f"value {c + 1} of the joint line, {{text}},")
    hands = np.empty((len(body_rows), 2))
    for k, (c, name) in enumerate(((3, "handLeftState"), (5, "handRightState"))):
        hands[:, k] = numbers_of(c, body_rows, name + " {text}")
    return {"joints": values.reshape(len(body_rows), N_JOINTS, _NTU_JOINT_FIELDS),
            "hands": hands}


# ---------------------------------------------------------------------------------------------
# Kinectron JSON


def read_kinectron(path: str | Path, body: int | None = None) -> Session:
    """Read a Kinectron recording (JSON list of body records).

    ``frame`` is the record's 0-based index in the list (a record holding a list of bodies
    counts as one frame); ``time_s`` is ``record_timestamp`` minus that of the body's first
    record, in seconds. Records with ``"tracked": false`` are no body. Joints carry no tracking
    state: 2 (tracked) where the three coordinates are numbers, 0 where one is null. A record
    without ``leftHandState``/``rightHandState`` gets 0 (unknown). ``body_id`` is the
    ``trackingId``.
    """
    path = Path(path)
    check_input_file(path, ImportFormatError)
    data = read_json(path)
    if not isinstance(data, list) or not data:
        raise ImportFormatError("a Kinectron recording is a non-empty JSON list of body "
                                "records", path=path)

    records: list[tuple[int, dict]] = []  # (frame, body record)
    for f, item in enumerate(data):
        bodies = item if isinstance(item, list) else [item]
        for record in bodies:
            if not isinstance(record, dict):
                raise ImportFormatError(f"frame {f}: a body record is a JSON object, found "
                                        f"{type(record).__name__}", path=path)
            if record.get("tracked", True) is not False:
                records.append((f, record))

    def body_key(f: int, record: dict) -> int:
        name = "trackingId" if "trackingId" in record else "bodyIndex"
        return int(checked_number(record.get(name), name, f"frame {f}", path, whole=True,
                                  low=0, high=BODY_ID_LIMIT, digits_ok=True))

    keys = [body_key(f, record) for f, record in records]
    present = list(dict.fromkeys(keys))
    points = [_kinectron_points(f, record, path) for f, record in records]
    tracked = [sum(int(np.isfinite(p).all(axis=1).sum())
                   for p, k in zip(points, keys, strict=True) if k == b) for b in present]
    chosen = present[choose_body(present, tracked, body, path, "trackingId")]
    mine = [i for i, k in enumerate(keys) if k == chosen]

    frames = np.array([records[i][0] for i in mine], dtype=np.int64)
    stamps_ms = np.array([_kinectron_number(records[i], "record_timestamp", path)
                          for i in mine])
    hands = np.array([[_kinectron_number(records[i], name, path, default=HandState.UNKNOWN,
                                         whole=True, low=0, high=max(HandState))
                       for name in ("leftHandState", "rightHandState")] for i in mine])
    points_m = np.stack([points[i] for i in mine])
    table = _wide_table(points_m, frame=frames,
                        time_s=(stamps_ms - stamps_ms[0]) / KINECTRON_MS_PER_S,
                        **dict(zip(HAND_COLUMNS, hands.T, strict=True)),
                        body_id=np.full(len(mine), chosen, dtype=np.int64))
    return session_from_frame(table, path, where=lambda i: f"frame {frames[i]}",
                              error=ImportFormatError, time_column="record_timestamp (ms)")


def _kinectron_number(entry: tuple[int, dict], name: str, path: Path,
                      default: float | None = None, **limits: Any) -> float:
    f, record = entry
    value = record.get(name, default)
    if value is None:
        raise ImportFormatError(f"frame {f}: the body record has no {name}", path=path)
    return float(checked_number(value, name, f"frame {f}", path, **limits))


def _kinectron_points(f: int, record: dict, path: Path) -> np.ndarray:
    """``(25, 3)`` camera-space metres of one body record; NaN where a coordinate is null."""
    joints = record.get("joints")
    if not isinstance(joints, list) or len(joints) != N_JOINTS:
        found = len(joints) if isinstance(joints, list) else "no"
        raise ImportFormatError(f"frame {f}: a body record needs {N_JOINTS} joints, found "
                                f"{found}", path=path)
    try:
        rows = [(j["cameraX"], j["cameraY"], j["cameraZ"]) for j in joints]
        # type(), not isinstance: a JSON true is a bool, and numpy would read "1.5" as 1.5
        if all(type(v) in (float, int) or v is None for row in rows for v in row):
            return np.array(rows, dtype=np.float64)  # None (JSON null) becomes NaN
    except (KeyError, TypeError, ValueError, OverflowError):
        pass
    for j, joint in enumerate(joints):  # find and name the faulty value
        for name in ("cameraX", "cameraY", "cameraZ"):
            if not isinstance(joint, dict) or name not in joint:
                raise ImportFormatError(f"frame {f}, joint {KINECT_JOINTS[j]}: no {name}",
                                        path=path)
            if joint[name] is not None:
                checked_number(joint[name], name, f"frame {f}, joint {KINECT_JOINTS[j]}", path,
                               low=-COORDINATE_LIMIT_M, high=COORDINATE_LIMIT_M)
    raise ImportFormatError(f"frame {f}: joints cannot be read", path=path)  # pragma: no cover
