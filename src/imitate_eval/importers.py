"""Importers: real recordings in other formats turned into a :class:`Session`.

Kinect v2 (camera-space metres in Kinect SDK 2.0 joint order, kept unchanged):

* NTU RGB+D ``.skeleton``: whitespace-separated text, 30 fps, no timestamps, up to two bodies per
  frame, each with its hand states and 25 joints ``x y z depthX depthY colorX colorY
  orientationW orientationX orientationY orientationZ trackingState``.
* Microsoft KinectReader CSV (LabanotationSuite): no header, one line per frame: a timestamp in
  100-ns ticks and 25 x (X, Y, Z, trackingState), then a trailing comma; one body.
* node-kinect2 JSON, the body frames of the Node.js ``kinect2`` package (``{bodies: [6 slots of
  {bodyIndex, tracked, trackingId, leftHandState, rightHandState, joints[25] {cameraX, cameraY,
  cameraZ, ...}}], floorClipPlane}``), as a list or wrapped in an object (``bodyFrames``, as
  ExerciseCheck stores a trial); and the body records of the apps built on it: Kinectron (a
  list of records with ``record_timestamp`` in ms) and ExerciseCheck (records of 20 joints).
  No per-joint tracking state; node-kinect2 and ExerciseCheck store no time (``--fps``).

Azure Kinect Body Tracking (32 joints in millimetres, the Azure depth camera's axes), converted
through the :data:`~imitate_eval.layouts.AZURE_KINECT` table:

* the JSON of the SDK's ``offline_processor`` sample: ``{frames: [{timestamp_usec, frame_id,
  bodies: [{body_id, joint_positions[32][3], joint_orientations[32][4]}]}], joint_names}``;
* a CSV with one row per frame and body and a header naming each joint's ``X, Y, Z`` and
  optionally its ``CONFIDENCE`` (``PELVIS_X, PELVIS_Y, PELVIS_Z, PELVIS_CONFIDENCE, ...``), a
  body id, a time in microseconds and a frame number.

:func:`detect_format` tells the formats apart by content, whatever the suffix. Every imported
table goes through the same checks as a session file
(:func:`imitate_eval.ingest.session_from_frame`). Rows in messages: ``line N`` (1-based) for
KinectReader, ``data row N`` (1-based, the header not counted) for Azure CSV, ``frame N`` (0-based
position in the file) for the others. ``docs/session-format.md`` documents every choice made here.
"""

from __future__ import annotations

import csv
import gzip
import io
import json
import math
import re
import zlib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from .errors import ImportFormatError
from .ingest import (
    COORDINATE_COLUMNS,
    COORDINATE_LIMIT_M,
    FLOOR_COLUMNS,
    FRAME_LIMIT,
    HAND_COLUMNS,
    STATE_COLUMNS,
    _float_columns,
    _integer_columns,
    _is_number,
    _is_number_column,
    brief,
    check_input_file,
    check_session_values,
    file_kind,
    first_text_line,
    session_from_frame,
    text_head_lines,
    utf8_error,
)
from .layouts import AZURE_KINECT, KINECT_V2, KINECT_V2_FIRST_20, SkeletonLayout, to_kinect_v2
from .session import DEFAULT_FPS, Session, make_session
from .skeleton import KINECT_JOINTS, N_JOINTS, HandState, TrackingState

#: KinectReader timestamps count hundred-nanosecond units (10,000,000 per second).
KINECTREADER_TICKS_PER_S = 10_000_000
KINECTREADER_FIELDS = 1 + 4 * N_JOINTS  # timestamp, then X, Y, Z, state per joint
#: Kinectron's ``record_timestamp`` is in milliseconds since the recording started.
KINECTRON_MS_PER_S = 1000.0
#: NTU RGB+D is recorded at the Kinect v2's 30 frames per second and stores no timestamps.
NTU_FPS = DEFAULT_FPS
#: Azure Kinect device timestamps count microseconds.
AZURE_US_PER_S = 1_000_000

_NTU_BODY_FIELDS = 10   # bodyID clippedEdges handLeftConfidence handLeftState ... trackingState
_NTU_JOINT_FIELDS = 12  # x y z depthX depthY colorX colorY orientationWXYZ trackingState
_NTU_BODY_BLOCK = 2 + N_JOINTS  # body line, the line "25", 25 joint lines
#: Body ids are stored as int64 (Kinect tracking ids are 64-bit; real ones stay below 2**63).
BODY_ID_LIMIT = 2**63 - 1
#: A frame rate given with ``--fps`` lies in this range (frames per second): the session's time
#: checks want a median step between 1 ms and 1 s.
FPS_RANGE = (1.0, 1000.0)

#: The formats :func:`detect_format` returns, and how messages name them.
FORMATS: dict[str, str] = {
    "session-csv": "session CSV",
    "session-parquet": "session Parquet",
    "ntu": "NTU RGB+D .skeleton",
    "kinectreader": "KinectReader CSV",
    "json": "Kinectron, node-kinect2 or ExerciseCheck JSON, Azure Kinect offline_processor JSON",
    "azure-csv": "Azure Kinect CSV",
}
SESSION_FORMATS = ("session-csv", "session-parquet")
TRIED = ", ".join(FORMATS.values())


def check_fps(fps: float | None, path: Path) -> float | None:
    """``--fps``, checked: None, or a finite rate in :data:`FPS_RANGE`."""
    if fps is None:
        return None
    low, high = FPS_RANGE
    if isinstance(fps, bool) or not isinstance(fps, int | float) or not math.isfinite(fps) \
            or not low <= fps <= high:
        raise ImportFormatError(f"--fps {fps}: a frame rate is a number of frames per second "
                                f"from {low:g} to {high:g}", path=path)
    return float(fps)


def _no_fps(fps: float | None, what: str, path: Path) -> None:
    if fps is not None:
        raise ImportFormatError(f"--fps {fps}: {what}; leave out --fps", path=path)


def import_recording(path: str | Path, body: int | None = None,
                     fps: float | None = None) -> Session:
    """Read a recording in a real non-session format as a :class:`Session`.

    Args:
        path: a ``.skeleton``, ``.json``, ``.csv`` or ``.csv.gz`` file in one of the formats of
            this module, recognised by its content (:func:`detect_format`).
        body: the body to keep: a body id (NTU ``bodyID``, node-kinect2 and Kinectron
            ``trackingId``, Azure ``body_id``) or, if no body has that id, an index into the
            bodies in order of first appearance. Without it, the body with the most tracked
            joints over the recording (ties: the first to appear). KinectReader, and Azure CSV
            without a body column, hold one body: only 0 or None.
        fps: the frame rate of a recording that stores no time (node-kinect2 body frames,
            ExerciseCheck records, Azure files without timestamps); an error for one that does.

    Raises:
        ImportFormatError: one line naming the file, line/frame and the problem.
    """
    path = Path(path)
    kind = file_kind(path)
    if kind not in (".skeleton", ".json", ".csv", ".csv.gz", ".parquet"):
        raise ImportFormatError(
            f"unsupported recording type {''.join(path.suffixes) or '(no suffix)'!r}; expected "
            f"a .skeleton, .json, .csv, .csv.gz or .parquet recording", path=path)
    check_input_file(path, ImportFormatError)
    fmt = detect_format(path)
    if fmt in SESSION_FORMATS:
        raise ImportFormatError(f"a {FORMATS[fmt]} in the wide format needs no import (map reads "
                                f"it as it is)", path=path)
    return read_recording(path, fmt, body=body, fps=fps)


def read_recording(path: Path, fmt: str, body: int | None = None,
                   fps: float | None = None) -> Session:
    """Read ``path`` as the importable format ``fmt`` of :func:`detect_format`."""
    fps = check_fps(fps, path)
    if fmt == "ntu":
        _no_fps(fps, "an NTU RGB+D recording has its own rate, 30 frames/s", path)
        if file_kind(path) == ".csv.gz":
            raise ImportFormatError("an NTU RGB+D recording compressed as .csv.gz: unpack it "
                                    "(gunzip) and name it .skeleton", path=path)
        return read_ntu_skeleton(path, body=body)
    if fmt == "kinectreader":
        _no_fps(fps, "a KinectReader recording has its own timestamps", path)
        return read_kinectreader(path, body=body)
    if fmt == "azure-csv":
        return read_azure_csv(path, body=body, fps=fps)
    if fmt == "json":
        data = read_json(path)
        if isinstance(data, dict) and "frames" in data:
            return read_azure_json(path, body=body, fps=fps, data=data)
        return read_node_kinect2(path, body=body, fps=fps, data=data)
    raise ValueError(f"not an importable format: {fmt!r}")  # pragma: no cover - a caller's bug


# ---------------------------------------------------------------------------------------------
# Which format a file holds


def azure_column_key(name: object) -> str:
    """A CSV column name as the Azure CSV reader compares it: upper case, ``.``, ``-`` and spaces
    as ``_``, the documentation's ``SPINE_NAVAL`` as the SDK's ``SPINE_NAVEL``."""
    key = re.sub(r"[\s.\-]+", "_", str(name).strip().upper())
    for alias, joint in AZURE_KINECT.aliases.items():
        key = key.replace(alias, joint)
    return key


_AZURE_X_COLUMNS = frozenset(f"{joint}_X" for joint in AZURE_KINECT.joints)


def _looks_like_ntu(lines: list[str], loose: bool) -> bool:
    """NTU's first line is the number of frames, its second that of the first frame's bodies.
    ``loose`` (a ``.skeleton`` file): the first line holds numbers only, so that the NTU reader
    names what is wrong with them."""
    first = lines[0].split()
    if loose:
        return bool(first) and all(_is_number(token) for token in first)
    return all(len(line.split()) == 1 and line.strip().isdigit() for line in lines[:2])


def detect_format(path: Path) -> str:
    """The format of a session or recording file, told by its content, the suffix only breaking
    ties: one of :data:`FORMATS`.

    JSON (first character ``[`` or ``{``), a KinectReader frame (an integer and 100 more fields),
    an Azure Kinect CSV header (``<JOINT>_X`` columns), a session CSV header (a column of the
    wide format, or numbers: the session reader then names the missing header), an NTU count
    line and Parquet's magic bytes. A ``.parquet`` file that is none of the importable text
    formats is left to the Parquet reader, a ``.skeleton`` whose first line holds numbers to
    the NTU reader, so that each names its own damage. Anything else is an ImportFormatError
    naming the formats tried.
    """
    path = Path(path)
    kind = file_kind(path) or ".csv"
    if kind != ".csv.gz":
        with path.open("rb") as fh:
            start = fh.read(4)
        if start == b"PAR1":
            return "session-parquet"
    try:
        lines = text_head_lines(path, kind, ImportFormatError)
    except ImportFormatError:
        if kind == ".parquet":
            return "session-parquet"  # binary: its reader says what is wrong with it
        raise
    if not lines:
        if kind == ".parquet":
            return "session-parquet"
        raise ImportFormatError("file is empty", path=path)
    first = lines[0].lstrip("\ufeff").strip()
    if first[:1] in ("[", "{"):
        return "json"
    if looks_like_kinectreader(first):
        return "kinectreader"
    if "," in first:
        names = [name.strip() for name in next(csv.reader([first]))]
        # The session's names first: its Head_x and Neck_x are Azure joints' too.
        session = any(_is_number_column(name) for name in names)
        if not session and any(azure_column_key(name) in _AZURE_X_COLUMNS for name in names):
            return "azure-csv"
        if kind == ".parquet":
            return "session-parquet"
        if session or sum(_is_number(name) for name in names) > len(names) // 2:
            return "session-csv"
    elif _looks_like_ntu(lines, loose=kind == ".skeleton"):
        return "ntu"
    if kind == ".parquet":
        return "session-parquet"
    raise ImportFormatError(f"looks like none of the formats read here (tried: {TRIED}); its "
                            f"first line is {_shown(first)}", path=path)


# ---------------------------------------------------------------------------------------------
# Shared pieces


def _wide_table(points_m: np.ndarray, joint_state: np.ndarray | None = None,
                **columns: np.ndarray) -> pd.DataFrame:
    """A wide-format table from ``(n, 25, 3)`` points, ``(n, 25)`` states and extra columns."""
    n = points_m.shape[0]
    data = dict(columns)
    data.update(zip(COORDINATE_COLUMNS, points_m.reshape(n, 3 * N_JOINTS).T, strict=True))
    if joint_state is not None:
        data.update(zip(STATE_COLUMNS, joint_state.T, strict=True))
    return pd.DataFrame(data)


class _RepeatedKey(Exception):
    """A JSON object names a key twice (json.loads would silently keep the last value)."""


def _unique_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    result = dict(pairs)
    if len(result) != len(pairs):
        seen: set[str] = set()
        for key, _ in pairs:
            if key in seen:
                raise _RepeatedKey(key)
            seen.add(key)
    return result


def read_json(path: Path) -> Any:
    """The parsed content of a JSON recording; one-line errors for text that is not UTF-8, is
    not JSON, names a key twice in one object or is nested too deeply to parse."""
    try:
        opener = gzip.open if file_kind(path) == ".csv.gz" else open
        with opener(path, "rb") as fh:
            return json.loads(fh.read(), object_pairs_hook=_unique_keys)
    except _RepeatedKey as exc:
        raise ImportFormatError(f"key {_shown(exc.args[0])} appears twice in one JSON object "
                                f"(which value is meant?)", path=path) from None
    except UnicodeDecodeError:
        raise utf8_error(path, ".json", ImportFormatError) from None
    except json.JSONDecodeError as exc:
        raise ImportFormatError(f"not valid JSON: {exc.msg} (line {exc.lineno}, column "
                                f"{exc.colno})", path=path) from None
    except RecursionError:
        raise ImportFormatError("not readable JSON: nested too deeply", path=path) from None
    except (OSError, EOFError, zlib.error) as exc:
        raise ImportFormatError(f"cannot be read ({getattr(exc, 'strerror', None) or brief(exc)})",
                                path=path) from None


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
# node-kinect2 JSON: body frames, and the body records of Kinectron and ExerciseCheck

#: Where wrappers keep the frames: ExerciseCheck's trials (``{"bodyFrames": ...}``).
BODY_FRAMES_KEYS = ("bodyFrames", "bodyframes", "BodyFrames")
#: Time fields of frames and records, in milliseconds: Kinectron's ``record_timestamp`` and the
#: ``timestamp`` (JavaScript's ``Date.now()``) that recorders add to node-kinect2 frames.
TIMESTAMP_FIELDS_MS = ("record_timestamp", "timestamp")
#: Body records by joint count: Kinect v2's 25 joints, or ExerciseCheck's first 20.
NODE_KINECT2_LAYOUTS: dict[int, SkeletonLayout] = {
    layout.n_joints: layout for layout in (KINECT_V2, KINECT_V2_FIRST_20)}
#: Largest inflated size of a deflated ``bodyFrames`` string (ExerciseCheck stores at most
#: 4,400 body records, some 50 MB of JSON): a bigger one is refused, not allocated.
INFLATE_LIMIT_BYTES = 1 << 30


def read_node_kinect2(path: str | Path, body: int | None = None, fps: float | None = None, *,
                      data: Any = None) -> Session:
    """Read node-kinect2 body frames, or Kinectron / ExerciseCheck body records (JSON).

    The document is a list of frames, or an object holding them under ``bodyFrames`` (as a
    list, its JSON text, or that text deflated as ExerciseCheck's ``pako.deflate`` stores it), or
    a list of one such object. A frame is either a node-kinect2 body frame, ``{bodies: [...],
    floorClipPlane: {x, y, z, w}}``, or a body record (a list of records: one frame of several
    bodies); a file holds one kind or the other. Records with ``"tracked": false`` are no body.

    Rows: body frames give one row per frame (0-based ``frame``), the chosen body's joints NaN
    with hands 1 (not tracked) where it is absent; records give one row per record of the
    chosen body, ``frame`` being the record's index in the list. ``time_s``: the rows'
    ``record_timestamp`` or ``timestamp`` (ms) minus the first row's, all rows having one or
    none; without, ``(frame - first frame) / fps``, which ``--fps`` must then give. Joints carry
    no tracking state: 2 where the three coordinates are numbers, 0 where one is null (and for
    the five joints ExerciseCheck drops). Hand states default to 0 (unknown); ``body_id`` is the
    ``trackingId`` (or ``bodyIndex`` without one); ``floorClipPlane`` gives the floor columns.
    """
    path = Path(path)
    if data is None:
        check_input_file(path, ImportFormatError)
        data = read_json(path)
    frames = _node_kinect2_frames(data, path)
    body_frames = _is_body_frame(frames[0])
    records: list[tuple[int, dict]] = []  # (frame, body record)
    frame_times: list[tuple[str, float] | None] = []  # body frames: their own time, if any
    floors: list[np.ndarray | None] = []
    for f, item in enumerate(frames):
        if _is_body_frame(item) != body_frames:
            first, this = ("a body frame", "a body record") if body_frames else \
                ("a body record", "a body frame")
            raise ImportFormatError(f"frame {f}: {this} where frame 0 is {first}; a recording "
                                    f"holds one kind", path=path)
        if body_frames:
            bodies = item["bodies"]
            if not isinstance(bodies, list):
                raise ImportFormatError(f"frame {f}: bodies is {_shown(bodies)}, not a JSON list "
                                        f"of body slots", path=path)
            frame_times.append(_time_ms(item, f, path))
            floors.append(_floor_clip_plane(item, f, path))
        else:
            bodies = item if isinstance(item, list) else [item]
        for record in bodies:
            if not isinstance(record, dict):
                raise ImportFormatError(f"frame {f}: a body record is a JSON object, found "
                                        f"{type(record).__name__}", path=path)
            if record.get("tracked", True) is False:
                continue
            if "joints" not in record and not body_frames:
                keys = ", ".join(str(k) for k in list(record)[:6]) or "none"
                what = ("a trial (with bodyFrames): a file holds one trial" if any(
                    key in record for key in BODY_FRAMES_KEYS) else "neither a body frame "
                    "(with bodies) nor a body record (with joints)")
                raise ImportFormatError(f"frame {f}: {what}; its keys: {_shown(keys)}",
                                        path=path)
            records.append((f, record))

    keys = [_body_key(f, record, path) for f, record in records]
    _no_body_twice([f for f, _ in records], keys, "trackingId", path)
    present = list(dict.fromkeys(keys))
    points, states = zip(*(_node_kinect2_points(f, record, path) for f, record in records),
                         strict=True) if records else ((), ())
    # joints read with coordinates (an estimated SpineShoulder, state 1, does not count)
    tracked = [sum(int((s == TrackingState.TRACKED).sum())
                   for s, k in zip(states, keys, strict=True) if k == b) for b in present]
    chosen = present[choose_body(present, tracked, body, path, "trackingId")]
    mine = [i for i, k in enumerate(keys) if k == chosen]

    def hands_of(i: int) -> list[float]:
        return [_kinectron_number(records[i], name, path, default=HandState.UNKNOWN, whole=True,
                                  low=0, high=max(HandState))
                for name in ("leftHandState", "rightHandState")]

    if body_frames:
        n = len(frames)
        frame = np.arange(n, dtype=np.int64)
        points_m = np.full((n, N_JOINTS, 3), np.nan)
        joint_state = np.zeros((n, N_JOINTS), dtype=np.int8)
        hands = np.full((n, 2), float(HandState.NOT_TRACKED))
        for i in mine:
            points_m[records[i][0]] = points[i]
            joint_state[records[i][0]] = states[i]
            hands[records[i][0]] = hands_of(i)
        times = frame_times
        what = "body frame"
    else:
        frame = np.array([records[i][0] for i in mine], dtype=np.int64)
        points_m = np.stack([points[i] for i in mine])
        joint_state = np.stack([states[i] for i in mine])
        hands = np.array([hands_of(i) for i in mine])
        times = [_time_ms(records[i][1], records[i][0], path) for i in mine]
        what = "body record"
    time_s, time_column = _row_times(times, frame, fps, what, path)
    extra = {}
    if any(plane is not None for plane in floors):
        planes = np.array([np.full(4, np.nan) if plane is None else plane for plane in floors])
        extra = dict(zip(FLOOR_COLUMNS, planes.T, strict=True))
    table = _wide_table(points_m, joint_state, frame=frame, time_s=time_s,
                        **dict(zip(HAND_COLUMNS, hands.T, strict=True)),
                        body_id=np.full(len(frame), chosen, dtype=np.int64), **extra)
    return session_from_frame(table, path, where=lambda i: f"frame {frame[i]}",
                              error=ImportFormatError, time_column=time_column)


#: The earlier name: Kinectron recordings are node-kinect2 body records with timestamps.
read_kinectron = read_node_kinect2


def _no_body_twice(frames: Sequence[int], keys: Sequence[int], id_name: str,
                   path: Path) -> None:
    """A body appears at most once in a frame."""
    seen: set[tuple[int, int]] = set()
    for pair in zip(frames, keys, strict=True):
        if pair in seen:
            raise ImportFormatError(f"frame {pair[0]}: {id_name} {pair[1]} appears twice",
                                    path=path)
        seen.add(pair)


def _is_body_frame(item: Any) -> bool:
    return isinstance(item, dict) and "bodies" in item


def _node_kinect2_frames(data: Any, path: Path) -> list:
    """The frames of a node-kinect2 document: a list, or unwrapped from ``bodyFrames``."""
    if isinstance(data, list) and len(data) == 1 and isinstance(data[0], dict) \
            and any(key in data[0] for key in BODY_FRAMES_KEYS):
        data = data[0]  # one trial saved as a list of one
    if isinstance(data, dict):
        key = next((key for key in BODY_FRAMES_KEYS if key in data), None)
        if key is not None:
            data = _decoded_frames(data[key], key, path)
        elif "bodies" in data:
            data = [data]  # a single body frame
        else:
            keys = ", ".join(str(k) for k in list(data)[:6]) or "none"
            raise ImportFormatError(
                f"a JSON object of none of the layouts read here (tried: node-kinect2 frames "
                f"under bodyFrames or a body frame with bodies, Azure Kinect frames under "
                f"frames); its keys: {_shown(keys)}", path=path)
    if not isinstance(data, list):
        raise ImportFormatError(f"a JSON {type(data).__name__}: a node-kinect2 or Kinectron "
                                f"recording is a list of frames or body records, or an object "
                                f"with bodyFrames", path=path)
    if not data:
        raise ImportFormatError("holds no frames (an empty list)", path=path)
    return data


def _decoded_frames(value: Any, key: str, path: Path) -> Any:
    """``bodyFrames`` as stored: a list, its JSON text, or that text deflated (zlib) into a
    string of byte values, as ExerciseCheck's ``pako.deflate(text, {to: 'string'})`` writes."""
    if not isinstance(value, str):
        return value
    text = value
    if value.lstrip()[:1] not in ("[", "{"):
        try:
            packed = value.encode("latin-1")  # one character per byte
            inflater = zlib.decompressobj()
            raw = inflater.decompress(packed, INFLATE_LIMIT_BYTES)
            if inflater.unconsumed_tail:
                raise ImportFormatError(f"{key}: the deflated frames inflate beyond "
                                        f"{INFLATE_LIMIT_BYTES >> 20} MiB", path=path)
            text = raw.decode("utf-8")
        except (UnicodeError, zlib.error):
            raise ImportFormatError(f"{key}: a string that is neither JSON nor deflated JSON",
                                    path=path) from None
    try:
        return json.loads(text, object_pairs_hook=_unique_keys)
    except _RepeatedKey as exc:
        raise ImportFormatError(f"{key}: key {_shown(exc.args[0])} appears twice in one JSON "
                                f"object", path=path) from None
    except json.JSONDecodeError as exc:
        raise ImportFormatError(f"{key}: not valid JSON: {exc.msg} (character {exc.pos})",
                                path=path) from None
    except RecursionError:
        raise ImportFormatError(f"{key}: not readable JSON: nested too deeply",
                                path=path) from None


def _body_key(f: int, record: dict, path: Path) -> int:
    name = "trackingId" if "trackingId" in record else "bodyIndex"
    return int(checked_number(record.get(name), name, f"frame {f}", path, whole=True, low=0,
                              high=BODY_ID_LIMIT, digits_ok=True))


def _time_ms(item: dict, f: int, path: Path) -> tuple[str, float] | None:
    """``(field, milliseconds)`` of a frame or record that has a time field, else None."""
    for name in TIMESTAMP_FIELDS_MS:
        if item.get(name) is not None:
            return name, float(checked_number(item[name], name, f"frame {f}", path))
    return None


def _row_times(times: list[tuple[str, float] | None], frame: np.ndarray, fps: float | None,
               what: str, path: Path) -> tuple[np.ndarray, str]:
    """``time_s`` of the rows and where it came from (for messages): the rows' own times in
    ms, or ``frame / fps`` where no row has one."""
    have = [t is not None for t in times]
    if all(have):
        if fps is not None:
            _no_fps(fps, f"the recording has its own timestamps ({times[0][0]}, ms)", path)
        stamps_ms = np.array([t[1] for t in times])
        return (stamps_ms - stamps_ms[0]) / KINECTRON_MS_PER_S, f"{times[0][0]} (ms)"
    if any(have):
        i, k = have.index(False), have.index(True)
        raise ImportFormatError(f"frame {frame[i]}: the {what} has no "
                                f"{' or '.join(TIMESTAMP_FIELDS_MS)}, but that of frame "
                                f"{frame[k]} has", path=path)
    return _frames_per_second(frame, fps, path, "node-kinect2 body frames and ExerciseCheck "
                                                "records store none")


def _frames_per_second(frame: np.ndarray, fps: float | None, path: Path,
                       why: str) -> tuple[np.ndarray, str]:
    """Times of frames numbered ``frame`` at ``--fps``, which a recording without timestamps
    needs."""
    if fps is None:
        raise ImportFormatError(f"no timestamps in the file ({why}): give the recording's frame "
                                f"rate with --fps (a Kinect streams 30 frames/s)", path=path)
    return (frame - frame[0]) / fps, f"frame / --fps {fps:g}"


def _floor_clip_plane(item: dict, f: int, path: Path) -> np.ndarray | None:
    """A body frame's ``floorClipPlane`` ``{x, y, z, w}`` as ``(4,)`` floats, or None."""
    plane = item.get("floorClipPlane")
    if plane is None:
        return None
    if not isinstance(plane, dict):
        raise ImportFormatError(f"frame {f}: floorClipPlane is {_shown(plane)}, not an object "
                                f"{{x, y, z, w}}", path=path)
    values = []
    for axis in "xyzw":
        if axis not in plane:
            raise ImportFormatError(f"frame {f}: floorClipPlane has no {axis}", path=path)
        values.append(float(checked_number(plane[axis], f"floorClipPlane.{axis}", f"frame {f}",
                                           path, low=-COORDINATE_LIMIT_M,
                                           high=COORDINATE_LIMIT_M)))
    return np.array(values)


def _kinectron_number(entry: tuple[int, dict], name: str, path: Path,
                      default: float | None = None, **limits: Any) -> float:
    f, record = entry
    value = record.get(name, default)
    if value is None:
        raise ImportFormatError(f"frame {f}: the body record has no {name}", path=path)
    return float(checked_number(value, name, f"frame {f}", path, **limits))


def _node_kinect2_points(f: int, record: dict, path: Path) -> tuple[np.ndarray, np.ndarray]:
    """``(25, 3)`` camera-space metres and ``(25,)`` tracking states of one body record: NaN,
    state 0, where a coordinate is null and for the joints a 20-joint (ExerciseCheck) record
    lacks, except SpineShoulder, which its layout derives (state 1, inferred)."""
    joints = record.get("joints")
    layout = NODE_KINECT2_LAYOUTS.get(len(joints)) if isinstance(joints, list) else None
    if layout is None:
        found = len(joints) if isinstance(joints, list) else "no"
        raise ImportFormatError(f"frame {f}: a body record needs {N_JOINTS} joints (or "
                                f"ExerciseCheck's 20), found {found}", path=path)
    try:
        rows = [(j["cameraX"], j["cameraY"], j["cameraZ"]) for j in joints]
        # type(), not isinstance: a JSON true is a bool, and numpy would read "1.5" as 1.5
        if all(type(v) in (float, int) or v is None for row in rows for v in row):
            values = np.array(rows, dtype=np.float64)  # None (JSON null) becomes NaN
            if np.isfinite(values[~np.isnan(values)]).all() and \
                    (np.abs(values[~np.isnan(values)]) <= COORDINATE_LIMIT_M).all():
                points_m, joint_state = to_kinect_v2(layout, values[None])
                return points_m[0], joint_state[0]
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


# ---------------------------------------------------------------------------------------------
# Azure Kinect Body Tracking: offline_processor JSON and CSV exports

#: The unit of the Azure layout's coordinates, for the per-value range check (100 m in mm).
_AZURE_COORDINATE_LIMIT = COORDINATE_LIMIT_M / AZURE_KINECT.metres_per_unit


def read_azure_json(path: str | Path, body: int | None = None, fps: float | None = None, *,
                    data: Any = None) -> Session:
    """Read the JSON that the Azure Kinect Body Tracking SDK's ``offline_processor`` writes.

    ``{frames: [{timestamp_usec, frame_id, num_bodies, bodies: [{body_id, joint_positions[32]
    [x, y, z] (mm), joint_orientations[32] [w, x, y, z]}]}], joint_names[32], ...}``. Joints are
    in ``joint_names`` order where that is given, else in the SDK's ``k4abt_joint_id_t`` order;
    they go through :data:`~imitate_eval.layouts.AZURE_KINECT` (mm to m, Azure axes to Kinect
    v2's, 32 joints to 25). One row per entry of ``frames``: ``frame`` is its ``frame_id`` (or
    its 0-based position), ``time_s`` its ``timestamp_usec`` minus the first frame's, in seconds
    (without timestamps: from ``--fps``); the chosen body's joints are NaN where it is absent.
    The format has no confidence, hand states or floor: joints with coordinates are tracked (2),
    hands unknown (0). Orientations are not read.
    """
    path = Path(path)
    if data is None:
        check_input_file(path, ImportFormatError)
        data = read_json(path)
    frames = data.get("frames") if isinstance(data, dict) else None
    if not isinstance(frames, list) or not frames:
        raise ImportFormatError(f"an Azure Kinect recording is an object with a non-empty list "
                                f"frames; found {_shown(frames)}", path=path)
    order = _azure_joint_order(data.get("joint_names"), path)
    stamps: list[int | None] = []
    frame_ids: list[int | None] = []
    entries: list[tuple[int, int, np.ndarray]] = []  # (frame, body_id, (32, 3) mm)
    for f, item in enumerate(frames):
        where = f"frame {f}"
        if not isinstance(item, dict):
            raise ImportFormatError(f"{where}: a frame is a JSON object, found "
                                    f"{type(item).__name__}", path=path)
        stamps.append(_optional_whole(item, "timestamp_usec", where, path, BODY_ID_LIMIT))
        frame_ids.append(_optional_whole(item, "frame_id", where, path, FRAME_LIMIT))
        bodies = item.get("bodies")
        if not isinstance(bodies, list):
            raise ImportFormatError(f"{where}: bodies is {_shown(bodies)}, not a JSON list",
                                    path=path)
        for record in bodies:
            if not isinstance(record, dict):
                raise ImportFormatError(f"{where}: a body is a JSON object, found "
                                        f"{type(record).__name__}", path=path)
            body_id = int(checked_number(record.get("body_id"), "body_id", where, path,
                                         whole=True, low=0, high=BODY_ID_LIMIT))
            positions = _azure_positions(record, f"{where}, body {body_id}", path)
            entries.append((f, body_id, positions[:, order] if order is not None else positions))
    if not entries:
        raise ImportFormatError(f"no body in any of the {len(frames)} frames", path=path)
    _no_body_twice([e[0] for e in entries], [e[1] for e in entries], "body_id", path)

    n = len(frames)
    points = np.full((n, AZURE_KINECT.n_joints, 3), np.nan)
    ids = [body_id for _, body_id, _ in entries]
    present = list(dict.fromkeys(ids))
    used = AZURE_KINECT.source_index[AZURE_KINECT.source_index >= 0]
    tracked = [sum(int(np.isfinite(p[:, used]).all(axis=0).sum()) for _, b, p in entries
                   if b == candidate) for candidate in present]
    chosen = present[choose_body(present, tracked, body, path, "body_id")]
    for f, body_id, positions in entries:
        if body_id == chosen:
            points[f] = positions.T
    points_m, joint_state = to_kinect_v2(AZURE_KINECT, points)
    _unit_checked(AZURE_KINECT, points_m, path)
    frame = _all_or_none(frame_ids, "frame_id", path)
    frame = np.arange(n, dtype=np.int64) if frame is None else frame
    stamp = _all_or_none(stamps, "timestamp_usec", path)
    if stamp is None:
        time_s, time_column = _frames_per_second(frame, fps, path,
                                                 "no frame has a timestamp_usec")
    else:
        _no_fps(fps, "the recording has its own timestamps (timestamp_usec)", path)
        time_s, time_column = (stamp - stamp[0]) / AZURE_US_PER_S, "timestamp_usec (µs)"
    table = _wide_table(points_m, joint_state, frame=frame, time_s=time_s,
                        body_id=np.full(n, chosen, dtype=np.int64))
    return session_from_frame(table, path, where=lambda i: f"frame {i}",
                              error=ImportFormatError, time_column=time_column)


#: A body in view of a depth sensor (0.5 m and more away) has a median |coordinate| of some
#: tenths of a metre or more; converted from a tracker's unit, a median below this many metres
#: means the file holds metres where the tracker writes a smaller unit.
UNIT_MEDIAN_FLOOR_M = 0.02


def _unit_checked(layout: SkeletonLayout, points_m: np.ndarray, path: Path) -> None:
    """Refuse a recording of a tracker that writes millimetres (or another unit below the metre)
    whose values are metres: converted, its body would be a thousand times too small."""
    values = np.abs(points_m[np.isfinite(points_m)])
    if layout.metres_per_unit >= 1.0 or values.size == 0:
        return
    median = float(np.median(values)) / layout.metres_per_unit
    if median < UNIT_MEDIAN_FLOOR_M / layout.metres_per_unit:
        unit = ("millimetres" if layout.metres_per_unit == 0.001
                else f"units of {layout.metres_per_unit:g} m")
        raise ImportFormatError(
            f"joint coordinates look like metres, not {unit} (median |value| {median:.4g} < "
            f"{UNIT_MEDIAN_FLOOR_M / layout.metres_per_unit:g}): {layout.name} writes {unit}",
            path=path)


def _optional_whole(item: dict, name: str, where: str, path: Path, high: int) -> int | None:
    value = item.get(name)
    if value is None:
        return None
    return int(checked_number(value, name, where, path, whole=True, low=0, high=high))


def _all_or_none(values: list[int | None], name: str, path: Path) -> np.ndarray | None:
    """``values`` as int64 when every frame has one, None when none has; an error otherwise."""
    have = [v is not None for v in values]
    if not any(have):
        return None
    if not all(have):
        raise ImportFormatError(f"frame {have.index(False)}: no {name}, but frame "
                                f"{have.index(True)} has one", path=path)
    return np.array(values, dtype=np.int64)


def _azure_joint_order(names: Any, path: Path) -> np.ndarray | None:
    """Where each joint of the file goes in the layout's order (``joint_names``), or None: the
    SDK's order."""
    if names is None:
        return None
    if not isinstance(names, list) or len(names) != AZURE_KINECT.n_joints \
            or not all(isinstance(name, str) for name in names):
        raise ImportFormatError(f"joint_names is {_shown(names)}: the {AZURE_KINECT.n_joints} "
                                f"Azure Kinect joint names", path=path)
    order = []
    for name in names:
        k = AZURE_KINECT.joint_position(name)
        if k is None:
            raise ImportFormatError(f"joint_names: {_shown(name)} is not an Azure Kinect joint",
                                    path=path)
        if k in order:
            raise ImportFormatError(f"joint_names: {name} appears twice", path=path)
        order.append(k)
    return np.argsort(np.array(order))  # file column of each layout joint


def _azure_positions(record: dict, where: str, path: Path) -> np.ndarray:
    """``(3, 32)`` millimetres of one body's ``joint_positions``; NaN for a null value."""
    rows = record.get("joint_positions")
    count = AZURE_KINECT.n_joints
    if not isinstance(rows, list) or len(rows) != count:
        found = len(rows) if isinstance(rows, list) else _shown(rows)
        raise ImportFormatError(f"{where}: joint_positions needs {count} joints, found {found}",
                                path=path)
    if all(type(row) is list and len(row) == 3 and all(type(v) in (float, int) or v is None
                                                        for v in row) for row in rows):
        try:
            values = np.array(rows, dtype=np.float64)
            known = values[~np.isnan(values)]
            if (np.abs(known) <= _AZURE_COORDINATE_LIMIT).all():
                return values.T
        except OverflowError:
            pass
    for k, row in enumerate(rows):  # find and name the faulty value
        joint = f"{where}, joint {AZURE_KINECT.joints[k]}"
        if not isinstance(row, list) or len(row) != 3:
            raise ImportFormatError(f"{joint}: a position is [x, y, z], found {_shown(row)}",
                                    path=path)
        for axis, value in zip("xyz", row, strict=True):
            if value is not None:
                checked_number(value, axis, joint, path, low=-_AZURE_COORDINATE_LIMIT,
                               high=_AZURE_COORDINATE_LIMIT)
    raise ImportFormatError(f"{where}: joint_positions cannot be read",  # pragma: no cover
                            path=path)


#: Column names (as :func:`azure_column_key` spells them) of a body id, a time in microseconds
#: and a frame number in Azure Kinect CSV exports.
AZURE_CSV_BODY = ("BODY_ID", "BODYID", "ID")
AZURE_CSV_TIME = ("TIMESTAMP_USEC", "TIMESTAMP_US", "TIME_USEC", "TIME_US", "TIMESTAMP", "TIME")
AZURE_CSV_FRAME = ("FRAME_ID", "FRAME", "FRAMECOUNT", "FRAME_COUNT", "FRAME_NUMBER")
#: Confidence level of a joint whose confidence column is absent while others are given: the
#: level the current SDK reports for an observed joint (K4ABT_JOINT_CONFIDENCE_MEDIUM).
AZURE_OBSERVED_LEVEL = 2


def read_azure_csv(path: str | Path, body: int | None = None,
                   fps: float | None = None) -> Session:
    """Read an Azure Kinect body-tracking CSV: a header row, one row per frame and body.

    Columns (names compared by :func:`azure_column_key`, any order, others ignored): ``<JOINT>_X,
    <JOINT>_Y, <JOINT>_Z`` in millimetres, Azure camera axes, for the 25 joints that stand for
    Kinect v2's (the clavicles, nose, eyes and ears may be absent); ``<JOINT>_CONFIDENCE``
    (0..3) for any of them; a body id (``BodyID``, ``body_id``, ``id``), a time in microseconds
    (``timestamp_usec``, ``Time``, ...) and a frame number (``frame_id``, ``FrameCount``, ...),
    each optional. The chosen body's rows become the session's, in file order: ``frame`` from
    the frame column (else 0, 1, ...), ``time_s`` from the time column minus its first value
    (else ``(frame - first frame) / fps``, from ``--fps``). Joints go through
    :data:`~imitate_eval.layouts.AZURE_KINECT`; a joint without confidence is tracked where it
    has coordinates.
    """
    path = Path(path)
    check_input_file(path, ImportFormatError)
    kind = file_kind(path) or ".csv"
    header = [name.strip() for name in next(csv.reader([first_text_line(
        path, kind, ImportFormatError)]))]
    keys = [azure_column_key(name) for name in header]
    for k, key in enumerate(keys):
        if key in keys[:k]:
            raise ImportFormatError(f"header: column {header[k]} appears more than once (as "
                                    f"{key})", path=path)
    try:
        raw = pd.read_csv(path, compression="gzip" if kind == ".csv.gz" else None,
                          low_memory=False, skipinitialspace=True, encoding="utf-8-sig")
    except UnicodeDecodeError:
        raise utf8_error(path, kind, ImportFormatError) from None
    except (pd.errors.ParserError, pd.errors.EmptyDataError, ValueError, OverflowError,
            OSError, EOFError, zlib.error) as exc:
        raise ImportFormatError(f"not an Azure Kinect CSV ({brief(exc)})", path=path) from None
    if len(raw) == 0:
        raise ImportFormatError("has a header but no data rows", path=path)
    if not isinstance(raw.index, pd.RangeIndex):  # pandas took the surplus for an index
        raise ImportFormatError(f"data row 1: {len(header) + raw.index.nlevels} fields, more "
                                f"than the header's {len(header)}", path=path)
    # Columns found by their compared spelling, named in messages as the file writes them.
    named = {azure_column_key(name): name for name in raw.columns}
    positions = np.arange(len(raw))
    args = (path, lambda i: f"data row {i + 1}", positions, ImportFormatError)

    layout = AZURE_KINECT
    used = sorted(set(layout.source_index[layout.source_index >= 0].tolist()))
    needed = [f"{layout.joints[k]}_{axis}" for k in used for axis in "XYZ"]
    missing = [name for name in needed if name not in named]
    if missing:
        shown = ", ".join(missing[:6]) + (f" and {len(missing) - 6} more" if len(missing) > 6
                                          else "")
        raise ImportFormatError(f"missing required column{'s' if len(missing) > 1 else ''} "
                                f"{shown} (an Azure Kinect CSV names each joint's X, Y, Z)",
                                path=path)
    n = len(raw)
    points = np.full((n, layout.n_joints, 3), np.nan)
    points[:, used] = _float_columns(raw, [named[key] for key in needed],
                                     *args).reshape(n, len(used), 3)
    with_confidence = [k for k in used if f"{layout.joints[k]}_CONFIDENCE" in named]
    confidence = None
    if with_confidence:
        confidence = np.full((n, layout.n_joints), AZURE_OBSERVED_LEVEL, dtype=np.int64)
        confidence[:, with_confidence] = _integer_columns(
            raw, [named[f"{layout.joints[k]}_CONFIDENCE"] for k in with_confidence], *args,
            allowed=tuple(range(len(layout.state_of_confidence))),
            meaning="an Azure Kinect confidence level (0 none, 1 low, 2 medium, 3 high)")
    points_m, joint_state = to_kinect_v2(layout, points, confidence)

    def column(keys: tuple[str, ...]) -> str | None:
        return next((named[key] for key in keys if key in named), None)

    body_column, time_column, frame_column = (column(AZURE_CSV_BODY), column(AZURE_CSV_TIME),
                                              column(AZURE_CSV_FRAME))
    if body_column is None:
        if body not in (None, 0):
            raise ImportFormatError(f"--body {body}: the file has no body id column (it holds "
                                    f"one body, index 0)", path=path)
        ids = np.zeros(n, dtype=np.int64)
    else:
        ids = _integer_columns(raw, [body_column], *args, limit=BODY_ID_LIMIT)[:, 0]
    present = list(dict.fromkeys(ids.tolist()))
    counted = (joint_state == TrackingState.TRACKED) & np.isfinite(points_m).all(axis=2)
    tracked = [int(counted[ids == b].sum()) for b in present]
    chosen = present[choose_body(present, tracked, body, path, "body id")]
    rows = np.flatnonzero(ids == chosen)
    _unit_checked(layout, points_m[rows], path)

    if frame_column is not None:
        frame = _integer_columns(raw, [frame_column], *args, limit=FRAME_LIMIT)[rows, 0]
    else:
        frame = np.arange(len(rows), dtype=np.int64)
    if time_column is None:
        time_s, time_name = _frames_per_second(frame, fps, path, "no time column")
    else:
        _no_fps(fps, f"the recording has its own times (column {time_column})", path)
        stamp = _float_columns(raw, [time_column], *args)[rows, 0]
        time_s, time_name = (stamp - stamp[0]) / AZURE_US_PER_S, f"{time_column} (µs)"
    extra = {} if body_column is None else {"body_id": ids[rows]}
    table = _wide_table(points_m[rows], joint_state[rows], frame=frame, time_s=time_s, **extra)
    return session_from_frame(table, path, where=lambda i: f"data row {rows[i] + 1}",
                              error=ImportFormatError, time_column=time_name)
