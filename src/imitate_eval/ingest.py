"""Reading, validating and writing session files (the wide format of the CLI contract).

A session file is CSV (``.csv``, ``.csv.gz``) or Parquet (``.parquet``) with one row per Kinect
frame: ``frame``, ``time_s``, ``J_x``/``J_y``/``J_z`` (metres, Kinect camera space) and
optionally ``J_state`` for each of the 25 joints J of :data:`~imitate_eval.skeleton.KINECT_JOINTS`,
``hand_left_state``/``hand_right_state``, ``head_pitch``/``head_yaw``/``head_roll`` (radians),
``true_<robot joint>`` (radians) and ``body_id``. ``docs/session-format.md`` lists every column,
its default and every check made here.

:func:`read_session` also accepts the formats of :mod:`imitate_eval.importers` (NTU RGB+D,
KinectReader, Kinectron, node-kinect2 and ExerciseCheck, Azure Kinect JSON and CSV), each
recognised by its content, so any recording can be given to ``map`` directly.

Messages name rows as ``data row N``: the 1-based count of data rows in the file, the header not
counted (CSV line N + 1). Importers name rows by their own convention (see importers.py).
"""

from __future__ import annotations

import csv
import gzip
import zlib
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from .atomic import write_atomic
from .errors import ImitateEvalError, SessionInputError
from .session import DEFAULT_FPS, SESSION_SUFFIXES, Session, make_session
from .skeleton import KINECT_JOINTS, N_JOINTS, TrackingState

#: Suffixes of session files in the wide format (``.csv.gz`` before ``.csv``).
WIDE_SUFFIXES: tuple[str, ...] = (".csv.gz", ".csv", ".parquet")
#: Suffixes of recordings read through :mod:`imitate_eval.importers` only.
IMPORT_SUFFIXES: tuple[str, ...] = tuple(s for s in SESSION_SUFFIXES if s not in WIDE_SUFFIXES)

AXES = ("x", "y", "z")
#: The 75 required coordinate columns, joint-major: ``SpineBase_x, SpineBase_y, ...``.
COORDINATE_COLUMNS: tuple[str, ...] = tuple(f"{j}_{a}" for j in KINECT_JOINTS for a in AXES)
STATE_COLUMNS: tuple[str, ...] = tuple(f"{j}_state" for j in KINECT_JOINTS)
HAND_COLUMNS: tuple[str, ...] = ("hand_left_state", "hand_right_state")
FACE_COLUMNS: tuple[str, ...] = ("head_pitch", "head_yaw", "head_roll")
#: Kinect's FloorClipPlane: the floor's unit normal in camera space and the sensor's height.
FLOOR_COLUMNS: tuple[str, ...] = ("floor_x", "floor_y", "floor_z", "floor_w")
TRUTH_PREFIX = "true_"
#: Columns of the format that hold numbers (with the ``true_`` columns).
_NUMBER_COLUMNS = frozenset((*COORDINATE_COLUMNS, *STATE_COLUMNS, *HAND_COLUMNS, *FACE_COLUMNS,
                             *FLOOR_COLUMNS, "frame", "time_s", "body_id"))

#: A body in view of a Kinect v2 (range about 0.5..4.5 m) has median |coordinate| near 1 m; a
#: median above this many "metres" is a file written in millimetres.
MILLIMETRE_MEDIAN_LIMIT = 20.0
#: Face angles beyond one turn cannot be radians; they are almost surely degrees.
FACE_ANGLE_LIMIT_RAD = 2.0 * np.pi
#: No Kinect sees a joint this far away (the v2's depth range ends near 4.5-8 m); a larger
#: coordinate is a corrupt value, and squaring it would overflow the geometry.
COORDINATE_LIMIT_M = 100.0
#: Frames of one recording follow each other at a median step in this range (Kinect v2: 1/30 s,
#: 1/15 s in low light); outside it the times are not seconds (milliseconds, microseconds...).
MEDIAN_STEP_RANGE_S = (1e-3, 1.0)
#: Longest time without a frame inside one recording; a larger jump is a bad value or a wrong
#: unit, and the balancer would simulate every 20 ms of it.
MAX_GAP_S = 600.0
#: Frame numbers are at most 2**53 in magnitude (exact as floats, for time = frame / 30; at
#: 30 frames/s that is 9.5 million years).
FRAME_LIMIT = 2**53

_BINARY_SNIFF_BYTES = 65536

#: ``where(i)`` names the i-th row (0-based position in the file's table) in a message.
RowNamer = Callable[[int], str]


def data_row(position: int) -> str:
    """Name of the row at 0-based table position ``position`` in a session file's messages."""
    return f"data row {position + 1}"


def file_kind(path: str | Path) -> str | None:
    """The recognised suffix of ``path`` (``.csv.gz``, ``.csv``, ``.parquet``, ``.skeleton``,
    ``.json``), case-insensitive, or None."""
    name = Path(path).name.lower()
    for suffix in SESSION_SUFFIXES:
        if name.endswith(suffix):
            return suffix
    return None


def check_input_file(path: Path, error: type[SessionInputError] = SessionInputError) -> None:
    """Raise ``error`` unless ``path`` is an existing, non-empty regular file."""
    if not path.exists():
        raise error("file not found", path=path)
    if not path.is_file():
        raise error("is not a regular file", path=path)
    if path.stat().st_size == 0:
        raise error("file is empty", path=path)


def first_text_line(path: Path, kind: str,
                    error: type[SessionInputError] = SessionInputError) -> str:
    """The first non-blank line of a (possibly gzip-compressed) text file.

    Raises ``error`` for binary content, a broken gzip stream or a file with only blank lines.
    """
    lines = text_head_lines(path, kind, error)
    if not lines:
        raise error("file is empty", path=path)
    return lines[0]


def text_head_lines(path: Path, kind: str,
                    error: type[SessionInputError] = SessionInputError) -> list[str]:
    """The non-blank lines in the first 64 KiB of a (possibly gzip-compressed) text file (the
    last one possibly cut); ``error`` for binary content or a broken gzip stream."""
    try:
        if kind == ".csv.gz":
            with gzip.open(path, "rb") as fh:
                head = fh.read(_BINARY_SNIFF_BYTES)
        else:
            with path.open("rb") as fh:
                head = fh.read(_BINARY_SNIFF_BYTES)
    except (OSError, EOFError, zlib.error) as exc:
        raise error(f"not a readable gzip file ({brief(exc)})", path=path) from None
    if b"\x00" in head:
        raise error("binary content: not a text file", path=path)
    try:
        text = head.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        # A multi-byte character cut by the sniff window is not a sign of binary content.
        if exc.start < len(head) - 4:
            line = head[: exc.start].count(b"\n") + 1
            raise error(f"not UTF-8 text: line {line}, byte {exc.start} cannot be decoded "
                        f"(binary file?)", path=path) from None
        text = head[: exc.start].decode("utf-8-sig")
    return [line for line in text.splitlines() if line.strip()]


def brief(exc: BaseException, limit: int = 160) -> str:
    """The first line of an exception's text, at most ``limit`` characters (libraries put whole
    schemas and tables into their messages)."""
    lines = str(exc).strip().splitlines()
    text = " ".join(lines[0].split()) if lines else type(exc).__name__
    return text if len(text) <= limit else text[: limit - 3] + "..."


def undecodable_position(path: Path, kind: str) -> tuple[int, int] | None:
    """``(line, byte offset)`` (1-based line, 0-based offset into the uncompressed text) of the
    first byte sequence of ``path`` that is not UTF-8, or None."""
    opener = gzip.open if kind == ".csv.gz" else open
    offset, line, pending = 0, 1, b""
    try:
        with opener(path, "rb") as fh:
            while True:
                chunk = fh.read(1 << 20)
                data = pending + chunk
                if not data:
                    return None
                try:
                    data.decode("utf-8")
                    good = len(data)
                except UnicodeDecodeError as exc:
                    if chunk and exc.end == len(data) and exc.reason == "unexpected end of data":
                        good = exc.start  # a character cut by the chunk: finish it next round
                    else:
                        return line + data[: exc.start].count(b"\n"), offset + exc.start
                line += data[:good].count(b"\n")
                offset += good
                pending = data[good:]
                if not chunk:
                    return None
    except (OSError, EOFError, zlib.error):
        return None


def read_session(path: str | Path, body: int | None = None,
                 fps: float | None = None) -> Session:
    """Read and validate a session file, or a recording in an importable format.

    Args:
        path: a ``.csv``, ``.csv.gz``, ``.parquet``, ``.skeleton`` or ``.json`` file: a session
            in the contract's wide format, or a recording of :mod:`imitate_eval.importers`. The
            content decides which (:func:`imitate_eval.importers.detect_format`).
        body: the body to keep: a ``body_id`` value for session files; for recordings a body ID
            or an index, as :func:`imitate_eval.importers.import_recording` explains.
        fps: the frame rate of a recording without timestamps; an error for a session file.

    Raises:
        SessionInputError: one line naming the file, row and/or column and the problem
            (:class:`~imitate_eval.errors.ImportFormatError` for importable formats).
    """
    from . import importers  # importers build on this module

    path = Path(path)
    kind = file_kind(path)
    if kind is None:
        raise SessionInputError(
            f"unsupported file type {''.join(path.suffixes) or '(no suffix)'!r}; expected "
            f"{', '.join(WIDE_SUFFIXES)} or an importable {', '.join(IMPORT_SUFFIXES)}",
            path=path)
    check_input_file(path)
    fmt = importers.detect_format(path)
    if fmt not in importers.SESSION_FORMATS:
        return importers.read_recording(path, fmt, body=body, fps=fps)
    if fps is not None:
        raise SessionInputError(f"--fps {fps}: a session file has its own times (time_s, or "
                                f"frame / 30); leave out --fps", path=path)
    if fmt == "session-parquet":
        table = _read_parquet(path)
    else:
        _check_header(first_text_line(path, kind), path)
        table = _read_csv(path, kind)
    return session_from_frame(table, path, body=body)


def _read_parquet(path: Path) -> pd.DataFrame:
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        # One thread: a session is small, and batch runs one process per core already.
        parquet = pq.ParquetFile(path, pre_buffer=False)
        schema = parquet.schema_arrow  # before the data: pyarrow refuses repeated names
    except (pa.ArrowException, OSError, ValueError) as exc:
        raise SessionInputError(f"not a readable Parquet file ({brief(exc)})", path=path) from None
    names = schema.names
    duplicated = sorted({name for name in names if names.count(name) > 1})
    if duplicated:
        raise SessionInputError(f"column {duplicated[0]} appears more than once", path=path)
    _check_parquet_types(schema, path)
    try:
        table = parquet.read(use_threads=False)
    except (pa.ArrowException, OSError, ValueError) as exc:
        raise SessionInputError(f"not a readable Parquet file ({brief(exc)})", path=path) from None
    if table.num_rows == 0:
        raise SessionInputError("has columns but no data rows", path=path)
    try:
        return table.to_pandas(use_threads=False)
    except (pa.ArrowException, ValueError, TypeError, OverflowError):
        pass
    for name in table.column_names:  # name the column pandas cannot hold
        try:
            table.column(name).to_pandas()
        except (pa.ArrowException, ValueError, TypeError, OverflowError) as exc:
            raise SessionInputError(f"column {name} ({table.schema.field(name).type}) cannot be "
                                    f"read: {brief(exc)}", path=path) from None
    raise SessionInputError("cannot be converted to a table", path=path)  # pragma: no cover


def _is_number_column(name: object) -> bool:
    """Whether a session column holds numbers by the format (coordinates, states, times...)."""
    return name in _NUMBER_COLUMNS or (isinstance(name, str) and name.startswith(TRUTH_PREFIX))


def _check_parquet_types(schema, path: Path) -> None:
    """Parquet columns are typed: a number column stored as text, booleans, dates or lists is a
    writer's error, named with its type (a CSV's text is checked cell by cell instead)."""
    import pyarrow as pa

    for field in schema:
        if not _is_number_column(field.name):
            continue
        kind = field.type.value_type if pa.types.is_dictionary(field.type) else field.type
        if not (pa.types.is_integer(kind) or pa.types.is_floating(kind)
                or pa.types.is_decimal(kind) or pa.types.is_null(kind)):
            raise SessionInputError(f"column {field.name} is of Parquet type {field.type}; it "
                                    f"holds numbers (an integer or floating-point type)",
                                    path=path)


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _check_header(first_line: str, path: Path) -> None:
    # pandas renames a repeated column to "X.1" silently; catch it on the raw header instead.
    names = [name.strip() for name in next(csv.reader([first_line]))]
    if sum(_is_number(name) for name in names) > len(names) // 2:
        raise SessionInputError("line 1 holds numbers, not column names: the header row is "
                                "missing (a session CSV starts with one, e.g. frame,time_s,"
                                "SpineBase_x,...)", path=path)
    seen: set[str] = set()
    for name in names:
        if name in seen:
            raise SessionInputError(f"header: column {name} appears more than once", path=path)
        seen.add(name)


def _read_csv(path: Path, kind: str) -> pd.DataFrame:
    try:
        table = pd.read_csv(path, compression="gzip" if kind == ".csv.gz" else None,
                            low_memory=False, skipinitialspace=True, encoding="utf-8-sig")
    except pd.errors.EmptyDataError:
        raise SessionInputError("file is empty", path=path) from None
    except (pd.errors.ParserError, ValueError, OverflowError) as exc:
        if isinstance(exc, UnicodeDecodeError):
            raise utf8_error(path, kind, SessionInputError) from None
        raise SessionInputError(f"not a valid CSV table ({brief(exc)})", path=path) from None
    except (OSError, EOFError, zlib.error) as exc:
        raise SessionInputError(f"cannot be read ({brief(exc)})", path=path) from None
    if len(table) == 0:
        raise SessionInputError("has a header but no data rows", path=path)
    if not isinstance(table.index, pd.RangeIndex):  # pandas took the surplus for an index
        raise SessionInputError(f"data row 1: {len(table.columns) + table.index.nlevels} "
                                f"fields, more than the header's {len(table.columns)}",
                                path=path)
    return table


def utf8_error(path: Path, kind: str,
               error: type[ImitateEvalError] = SessionInputError) -> ImitateEvalError:
    """The error for a text file that is not UTF-8, naming the line and byte where it fails
    (a parser's own position is relative to the block it was decoding)."""
    where = undecodable_position(path, kind)
    at = f": line {where[0]}, byte {where[1]} cannot be decoded" if where else ""
    return error(f"not UTF-8 text{at}", path=path)


# ---------------------------------------------------------------------------------------------
# DataFrame -> Session, with every value check


def _raw_text(column: pd.Series, position: int) -> str:
    value = column.iloc[position]
    if isinstance(value, list | tuple | np.ndarray):
        return "a list"
    if not isinstance(value, str | bytes | int | float | np.generic | None):
        return f"a {type(value).__name__}"
    if pd.isna(value):
        return "an empty cell"
    text = repr(value) if isinstance(value, str | bytes) else str(value)
    return text if len(text) <= 40 else text[:37] + "..."


#: Kinds of column (pandas' inference) that hold numbers, possibly as text (CSV cells).
_NUMBER_KINDS = {"string", "mixed", "floating", "integer", "mixed-integer-float",
                 "mixed-integer", "decimal", "empty", "unicode"}


def _non_number_kind(column: pd.Series) -> str | None:
    """What a column holds if it cannot be numbers by its type (booleans, dates...), else None."""
    dtype = column.dtype
    if pd.api.types.is_bool_dtype(dtype):
        return "true/false values"
    if pd.api.types.is_numeric_dtype(dtype):
        return "complex numbers" if pd.api.types.is_complex_dtype(dtype) else None
    if isinstance(dtype, pd.CategoricalDtype):
        return _non_number_kind(column.astype(object))
    if pd.api.types.is_object_dtype(dtype) or pd.api.types.is_string_dtype(dtype):
        kind = pd.api.types.infer_dtype(column, skipna=True)
        return None if kind in _NUMBER_KINDS else f"{kind} values"
    return f"{dtype} values"


class _NumericColumns:
    """A table's numeric (not boolean) columns as one float64 matrix, converted once: pandas
    spends some 40 us on each column it hands out, numpy a few nanoseconds."""

    def __init__(self, table: pd.DataFrame) -> None:
        numeric = [pd.api.types.is_numeric_dtype(d) and not pd.api.types.is_bool_dtype(d)
                   for d in table.dtypes]
        if all(numeric):
            self.values = table.to_numpy(dtype=np.float64, na_value=np.nan)
            names = table.columns
        else:
            keep = np.flatnonzero(numeric)
            self.values = table.iloc[:, keep].to_numpy(dtype=np.float64, na_value=np.nan)
            names = table.columns[keep]
        self.index = {name: k for k, name in enumerate(names)}

    def floats(self, names: Sequence[str]) -> np.ndarray | None:
        """``(n, len(names))`` copy of the named columns, or None if one is not numeric."""
        try:
            return self.values[:, [self.index[name] for name in names]]
        except KeyError:
            return None


def _float_columns(table: pd.DataFrame, names: tuple[str, ...] | list[str],
                   source: Path, where: RowNamer, positions: np.ndarray,
                   error: type[SessionInputError],
                   numbers: _NumericColumns | None = None) -> np.ndarray:
    """``(n, len(names))`` float64 of the named columns; raise on a non-numeric cell."""
    block = None if numbers is None else numbers.floats(names)
    if block is not None:
        return block
    out = np.empty((len(table), len(names)), dtype=np.float64)
    for k, name in enumerate(names):
        column = table[name]
        kind = _non_number_kind(column)
        if kind is not None:
            raise error(f"column {name} holds {kind}, not numbers", path=source)
        if pd.api.types.is_numeric_dtype(column):
            out[:, k] = column.to_numpy(dtype=np.float64, na_value=np.nan)
            continue
        if isinstance(column.dtype, pd.CategoricalDtype):
            column = column.astype(object)
        try:
            numbers = pd.to_numeric(column, errors="coerce")
        except (TypeError, ValueError):  # lists, dicts, ... in an object column
            scalar = column.map(lambda v: isinstance(v, str | int | float | np.generic | None))
            i = int(np.argmin(scalar.to_numpy(dtype=bool)))
            raise error(f"{where(positions[i])}, column {name}: {_raw_text(column, i)} is not "
                        f"a number", path=source) from None
        bad = np.flatnonzero(numbers.isna().to_numpy() & column.notna().to_numpy())
        if bad.size:
            i = int(bad[0])
            raise error(f"{where(positions[i])}, column {name}: {_raw_text(column, i)} is not "
                        f"a number", path=source)
        out[:, k] = numbers.to_numpy(dtype=np.float64, na_value=np.nan)
    return out


def _integer_columns(table: pd.DataFrame, names: tuple[str, ...] | list[str], source: Path,
                     where: RowNamer, positions: np.ndarray, error: type[SessionInputError],
                     allowed: tuple[int, ...] | None = None, meaning: str = "",
                     numbers: _NumericColumns | None = None,
                     limit: int = 2**63 - 1) -> np.ndarray:
    """``(n, len(names))`` int64 of the named columns; each cell an integer (in ``allowed``)
    of magnitude at most ``limit``.

    ``numbers`` (the table's number columns as one float64 array) is the fast path; float64
    holds integers exactly up to 2**53 only, so larger ones are read a column at a time: an
    integer column as int64 (exact), any other through floats, refused beyond 2**53.
    """
    out = np.empty((len(table), len(names)), dtype=np.int64)
    values = None if numbers is None else numbers.floats(names)
    if values is not None and (np.abs(values) > 2**53).any():
        values = None  # float64 rounds these: read them exactly, a column at a time
    if values is not None:
        float_names = list(enumerate(names))
    else:
        float_names = []
        for k, name in enumerate(names):
            column = table[name]
            if pd.api.types.is_integer_dtype(column) and not column.isna().any():
                exact = column.to_numpy()
                # unsigned values beyond int64 would wrap round to negative ones
                big = (exact > limit) if exact.dtype.kind == "u" else (
                    (exact > limit) | (exact < -limit))
                if big.any():
                    i = int(np.argmax(big))
                    raise error(f"{where(positions[i])}, column {name}: {exact[i]} is beyond "
                                f"{limit:.4g} in magnitude", path=source)
                out[:, k] = exact.astype(np.int64)
            else:
                float_names.append((k, name))
        if float_names:
            values = _float_columns(table, [name for _, name in float_names], source, where,
                                    positions, error)
    if float_names:
        bound = min(2**53, limit)
        with np.errstate(invalid="ignore"):
            bad = ~np.isfinite(values) | (values != np.round(values)) | (np.abs(values) > bound)
        if bad.any():
            i, k = np.argwhere(bad)[0]
            name = float_names[k][1]
            value = values[i, k]
            what = (f"is beyond {bound:.4g} in magnitude"
                    if np.isfinite(value) and value == np.round(value) else "is not an integer")
            raise error(f"{where(positions[i])}, column {name}: "
                        f"{_raw_text(table[name], int(i))} {what}", path=source)
        for (k, _), column in zip(float_names, values.T, strict=True):
            out[:, k] = column.astype(np.int64)
    if allowed is not None:
        bad = ~np.isin(out, allowed)
        if bad.any():
            i, k = np.argwhere(bad)[0]
            raise error(f"{where(positions[i])}, column {names[k]}: {out[i, k]} is not "
                        f"{meaning}", path=source)
    return out


def _select_body(table: pd.DataFrame, body: int | None, source: Path, where: RowNamer,
                 error: type[SessionInputError]) -> tuple[pd.DataFrame, np.ndarray, int | None]:
    """Keep the rows of one body; return them, their 0-based positions, and its id."""
    positions = np.arange(len(table))
    if "body_id" not in table.columns:
        if body is not None:
            raise error(f"--body {body}: the file has no body_id column (it holds one body; "
                        f"leave out --body)", path=source)
        return table, positions, None
    ids = _integer_columns(table, ["body_id"], source, where, positions, error)[:, 0]
    present = list(dict.fromkeys(ids.tolist()))  # in order of first appearance
    if body is None:
        if len(present) > 1:
            raise error(f"column body_id holds several bodies ({', '.join(map(str, present))}); "
                        f"choose one with --body", path=source)
        chosen = present[0]
    elif body in present:
        chosen = body
    else:
        raise error(f"--body {body}: no such body_id (present: "
                    f"{', '.join(map(str, present))})", path=source)
    keep = ids == chosen
    if keep.all():
        return table, positions, int(chosen)
    return table.loc[keep].reset_index(drop=True), positions[keep], int(chosen)


def _first_decreasing(values: np.ndarray) -> int | None:
    """Index i > 0 of the first value not strictly greater than value i - 1, or None."""
    bad = np.flatnonzero(np.diff(values) <= 0)
    return None if bad.size == 0 else int(bad[0]) + 1


def _unit_guess(median_step: float) -> str:
    """What unit a median frame step most likely is in, as a hint for the message."""
    kinect_step_s = 1.0 / DEFAULT_FPS
    for per_second, unit in ((1e3, "milliseconds"), (1e6, "microseconds"),
                             (1e7, "100-ns ticks"), (1e9, "nanoseconds"),
                             (1 / 60, "minutes"), (1 / 3600, "hours")):
        if kinect_step_s * per_second / 3 <= median_step <= kinect_step_s * per_second * 3:
            return f" (are these {unit}?)"
    return ""


def _check_time_steps(time_s: np.ndarray, where: RowNamer, positions: np.ndarray,
                      error: type[SessionInputError], source: Path,
                      time_column: str | None) -> None:
    """Times are seconds: the frames' median step and the longest gap are those of a recording.

    Times in milliseconds or microseconds, or a timestamp column, would otherwise make the
    balancer simulate hours to years, every 20 ms of them.
    """
    if len(time_s) < 2:
        return
    steps = np.diff(time_s)
    median = float(np.median(steps))
    what = (f"column {time_column}" if time_column is not None
            else "column frame (there is no time_s: time = frame / 30)")
    low, high = MEDIAN_STEP_RANGE_S
    i = int(np.argmax(steps))
    jump = error(f"{where(positions[i + 1])}, {what}: the time jumps by {steps[i]:.4g} s after "
                 f"{where(positions[i])}; more than {MAX_GAP_S:g} s without a frame is not one "
                 f"recording (a bad value?)", path=source)
    others = np.delete(steps, i)
    typical = float(np.median(others)) if others.size else median
    if steps[i] > MAX_GAP_S and low <= typical <= high:  # one bad value among good steps
        raise jump
    if not low <= median <= high:
        # the unit is guessed for the format's own time columns, not an importer's converted one
        guess = _unit_guess(median) if time_column in ("time_s", None) else ""
        raise error(f"{what}: the median step between frames is {median:.4g}, not about 1/30 s "
                    f"as from a Kinect v2 at 30 frames/s; the format wants seconds{guess}",
                    path=source)
    if steps[i] > MAX_GAP_S:
        raise jump


def check_session_values(session: Session, where: RowNamer, positions: np.ndarray,
                         error: type[SessionInputError] = SessionInputError, *,
                         time_column: str | None = "time_s") -> None:
    """The checks every session passes, whatever file it came from.

    Frames and times strictly increase, times are seconds (:func:`_check_time_steps`); a joint
    that is tracked or inferred has finite coordinates; coordinates are metres, not
    millimetres, and within :data:`COORDINATE_LIMIT_M`; at least one joint is tracked in some
    frame; face angles are radians. ``positions[i]`` is the file-table position of session row
    i, named by ``where``; ``time_column`` names where the times came from (None: frame / 30).
    """
    source = session.source
    i = _first_decreasing(session.frame)
    if i is not None:
        raise error(f"{where(positions[i])}: frame {session.frame[i]} is not greater than "
                    f"frame {session.frame[i - 1]} of {where(positions[i - 1])} "
                    f"(frames must strictly increase)", path=source)
    bad = np.flatnonzero(~np.isfinite(session.time_s))
    if bad.size:
        raise error(f"{where(positions[bad[0]])}, column time_s: {session.time_s[bad[0]]} is "
                    f"not a finite time", path=source)
    i = _first_decreasing(session.time_s)
    if i is not None:
        raise error(f"{where(positions[i])}: time_s {float(session.time_s[i])!r} is not "
                    f"greater than {float(session.time_s[i - 1])!r} of {where(positions[i - 1])} "
                    f"(times must strictly increase)", path=source)
    _check_time_steps(session.time_s, where, positions, error, source, time_column)
    finite = np.isfinite(session.points_m)
    present = session.joint_state != TrackingState.NOT_TRACKED
    bad = present & ~finite.all(axis=2)
    if bad.any():
        i, j = np.argwhere(bad)[0]
        state = TrackingState(int(session.joint_state[i, j]))
        x, y, z = session.points_m[i, j]
        raise error(f"{where(positions[i])}, joint {KINECT_JOINTS[j]}: coordinates "
                    f"({x}, {y}, {z}) are not finite but the joint is {state.name.lower()} "
                    f"(state {state.value}); give its coordinates or mark it state 0",
                    path=source)
    coordinates = np.abs(session.points_m[present])
    if coordinates.size:
        median = float(np.median(coordinates))
        if median > MILLIMETRE_MEDIAN_LIMIT:
            raise error(f"joint coordinates look like millimetres (median |value| "
                        f"{median:.4g} > {MILLIMETRE_MEDIAN_LIMIT:g}); the format wants metres",
                        path=source)
    # Any finite value, even of an untracked joint: the similarity stage reads them all.
    far = finite & (np.abs(np.where(finite, session.points_m, 0.0)) > COORDINATE_LIMIT_M)
    if far.any():
        i, j, a = np.argwhere(far)[0]
        raise error(f"{where(positions[i])}, column {KINECT_JOINTS[j]}_{AXES[a]}: "
                    f"{session.points_m[i, j, a]:.6g} m is beyond {COORDINATE_LIMIT_M:g} m from "
                    f"the sensor (a Kinect sees to about 8 m): a corrupt value?", path=source)
    if session.n_frames and not session.tracked.any():
        raise error(f"no joint is tracked in any of the {session.n_frames} frames (every "
                    f"coordinate is empty or NaN, or every state is 0): nothing can be mapped",
                    path=source)
    if session.face_angles_rad is not None:
        angles = session.face_angles_rad
        with np.errstate(invalid="ignore"):
            bad = np.isinf(angles) | (np.abs(angles) > FACE_ANGLE_LIMIT_RAD)
        if bad.any():
            i, k = np.argwhere(bad)[0]
            raise error(f"{where(positions[i])}, column {FACE_COLUMNS[k]}: {angles[i, k]} is "
                        f"not an angle in radians (beyond ±2π: degrees?)", path=source)
    if session.floor_plane is not None:
        plane = session.floor_plane
        normal = np.linalg.norm(plane[:, :3], axis=1)
        with np.errstate(invalid="ignore"):
            # A frame without a floor is all zeros (Kinect) or NaN; otherwise a unit normal.
            unknown = np.isnan(plane).any(axis=1) | (plane == 0.0).all(axis=1)
            bad = ~unknown & (~np.isfinite(plane).all(axis=1)
                              | (np.abs(normal - 1.0) > 0.05))
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise error(f"{where(positions[i])}, columns {', '.join(FLOOR_COLUMNS)}: "
                        f"{tuple(float(v) for v in plane[i])} is not a floor plane (a unit "
                        f"normal and a height; all zero or empty where the sensor found no "
                        f"floor)", path=source)
    for name, values in session.truth_rad.items():
        bad = np.flatnonzero(np.isinf(values))
        if bad.size:
            raise error(f"{where(positions[bad[0]])}, column {TRUTH_PREFIX}{name}: "
                        f"{values[bad[0]]} is not a finite angle", path=source)


def session_from_frame(table: pd.DataFrame, source: str | Path, body: int | None = None, *,
                       where: RowNamer = data_row,
                       error: type[SessionInputError] = SessionInputError,
                       time_column: str = "time_s") -> Session:
    """Validate a table in the wide format and build its :class:`Session`.

    Args:
        table: one row per frame, columns as in ``docs/session-format.md``; extra columns are
            ignored.
        source: the file it came from (for messages and ``Session.source``).
        body: ``body_id`` to keep when the table holds several bodies.
        where: names the row at a 0-based table position in messages (default ``data row N``,
            1-based).
        error: the exception class raised (importers pass ImportFormatError).
        time_column: where ``time_s`` came from, for messages (importers name their
            timestamp field).

    Defaults of absent optional columns: ``frame`` = 0-based table position, ``time_s`` =
    frame / 30 (:data:`~imitate_eval.session.DEFAULT_FPS`), ``J_state`` = 2 (tracked) where the
    joint's three coordinates are all numbers and 0 where any is empty/NaN (an infinite value
    stays "tracked" and is then rejected), hand states 0 (unknown), no face angles, no ground
    truth, no body id.
    """
    source = Path(source)
    if len(table) == 0:
        raise error("has a header but no data rows", path=source)
    table, positions, body_id = _select_body(table, body, source, where, error)
    columns = set(table.columns)
    missing = [name for name in COORDINATE_COLUMNS if name not in columns]
    if missing:
        shown = ", ".join(missing[:6]) + (f" and {len(missing) - 6} more" if len(missing) > 6
                                          else "")
        hint = "; is the header row missing?" if len(missing) == len(COORDINATE_COLUMNS) else ""
        raise error(f"missing required column{'s' if len(missing) > 1 else ''} {shown}{hint}",
                    path=source)
    n = len(table)
    args = (source, where, positions, error)
    numbers = _NumericColumns(table)

    points_m = _float_columns(table, COORDINATE_COLUMNS, *args,
                              numbers=numbers).reshape(n, N_JOINTS, 3)
    joint_state = np.where(np.isnan(points_m).any(axis=2), TrackingState.NOT_TRACKED,
                           TrackingState.TRACKED).astype(np.int8)
    given_states = [j for j, name in enumerate(STATE_COLUMNS) if name in columns]
    if given_states:
        joint_state[:, given_states] = _integer_columns(
            table, [STATE_COLUMNS[j] for j in given_states], *args,
            allowed=tuple(int(s) for s in TrackingState),
            meaning="a tracking state (0 not tracked, 1 inferred, 2 tracked)", numbers=numbers)

    frame = (_integer_columns(table, ["frame"], *args, limit=FRAME_LIMIT)[:, 0]
             if "frame" in columns else positions.astype(np.int64))
    time_s = _float_columns(table, ["time_s"], *args)[:, 0] if "time_s" in columns else None

    hand_state = None
    if columns & set(HAND_COLUMNS):
        hand_state = np.zeros((n, 2), dtype=np.int8)  # HandState.UNKNOWN where absent
        for k, name in enumerate(HAND_COLUMNS):
            if name in columns:
                hand_state[:, k] = _integer_columns(
                    table, [name], *args, allowed=(0, 1, 2, 3, 4),
                    meaning="a hand state (0 unknown, 1 not tracked, 2 open, 3 closed, "
                            "4 lasso)")[:, 0]

    def column_group(names: tuple[str, ...], what: str) -> np.ndarray | None:
        """``(n, len(names))`` floats of a group of columns that come together, or None."""
        present = [name for name in names if name in columns]
        if not present:
            return None
        absent = [name for name in names if name not in columns]
        if absent:
            raise error(f"column {present[0]} needs {', '.join(absent)} as well ({what} come "
                        f"as {', '.join(names[:-1])} and {names[-1]} together)", path=source)
        return _float_columns(table, names, *args)

    face_angles_rad = column_group(FACE_COLUMNS, "face angles")
    floor_plane = column_group(FLOOR_COLUMNS, "a floor plane's values")

    truth_names = [name for name in table.columns
                   if isinstance(name, str) and name.startswith(TRUTH_PREFIX)
                   and len(name) > len(TRUTH_PREFIX)]
    truth_rad = {}
    if truth_names:
        values = _float_columns(table, truth_names, *args, numbers=numbers)
        truth_rad = {name[len(TRUTH_PREFIX):]: values[:, k].copy()
                     for k, name in enumerate(truth_names)}

    session = make_session(points_m, source=source, time_s=time_s, frame=frame,
                           joint_state=joint_state, hand_state=hand_state,
                           face_angles_rad=face_angles_rad, truth_rad=truth_rad,
                           body_id=body_id, floor_plane=floor_plane)
    check_session_values(session, where, positions, error,
                         time_column=time_column if "time_s" in columns else None)
    return session


# ---------------------------------------------------------------------------------------------
# Session -> DataFrame -> file


def session_to_frame(session: Session) -> pd.DataFrame:
    """The session as a wide-format table, one row per frame.

    Columns: ``frame``, ``time_s``, then per joint ``J_x, J_y, J_z, J_state``,
    ``hand_left_state``, ``hand_right_state``, ``head_pitch, head_yaw, head_roll`` (if the
    session has face angles), ``true_<joint>`` for each ground-truth joint, ``body_id`` (if
    known).
    """
    columns: dict[str, np.ndarray] = {
        "frame": np.asarray(session.frame, dtype=np.int64),
        "time_s": np.asarray(session.time_s, dtype=np.float64),
    }
    for j, joint in enumerate(KINECT_JOINTS):
        for a, axis in enumerate(AXES):
            columns[f"{joint}_{axis}"] = session.points_m[:, j, a]
        columns[STATE_COLUMNS[j]] = session.joint_state[:, j].astype(np.int8)
    for k, name in enumerate(HAND_COLUMNS):
        columns[name] = session.hand_state[:, k].astype(np.int8)
    if session.face_angles_rad is not None:
        for k, name in enumerate(FACE_COLUMNS):
            columns[name] = session.face_angles_rad[:, k]
    if session.floor_plane is not None:
        for k, name in enumerate(FLOOR_COLUMNS):
            columns[name] = session.floor_plane[:, k]
    for name, values in session.truth_rad.items():
        columns[f"{TRUTH_PREFIX}{name}"] = np.asarray(values, dtype=np.float64)
    if session.body_id is not None:
        columns["body_id"] = np.full(session.n_frames, session.body_id, dtype=np.int64)
    return pd.DataFrame(columns)


def session_file_kind(path: str | Path) -> str:
    """The wide-format suffix a session is written as (``.parquet``, ``.csv``, ``.csv.gz``)."""
    kind = file_kind(path)
    if kind not in WIDE_SUFFIXES:
        suffix = "".join(Path(path).suffixes) or "(no suffix)"
        raise SessionInputError(f"cannot write a session as {suffix!r}; use .parquet, .csv or "
                                f".csv.gz", path=path)
    return kind


def write_session(session: Session, path: str | Path) -> Path:
    """Write ``session`` to ``path`` (``.parquet``, ``.csv`` or ``.csv.gz`` by suffix), atomically.

    Floats are written with the shortest text that parses back to the same double, and missing
    values (NaN) as empty cells, so ``read_session(write_session(s, p))`` equals ``s`` exactly.
    """
    import pyarrow as pa
    import pyarrow.csv as pa_csv
    import pyarrow.parquet as pq

    path = Path(path)
    kind = session_file_kind(path)
    # from_pandas turns NaN into nulls: empty CSV cells, Parquet nulls; both read back as NaN.
    table = pa.Table.from_pandas(session_to_frame(session), preserve_index=False)

    def write(tmp: Path) -> None:
        if kind == ".parquet":
            pq.write_table(table, tmp)
        elif kind == ".csv":
            pa_csv.write_csv(table, tmp)
        else:
            with gzip.open(tmp, "wb", compresslevel=1) as fh:  # speed over the last 7 %
                pa_csv.write_csv(table, fh)

    return write_atomic(path, write)
