"""A property-based fuzzer over every reader: whatever the input, the tool ends cleanly.

"Cleanly" is the contract of the command line: exit 0, or exit 1 (2 for ``check``'s unusable
folders) with exactly one line that is the tool's own message; never a traceback, never an
"internal error". Each reader is driven through the CLI in this process (``import``, ``check``)
or through its library entry point judged by the CLI's own error wrapper
(:func:`imitate_eval.cli.describe_failure`), which is what turns an exception into the exit code
and the line.

Inputs are valid files with hypothesis-chosen damage: cells replaced by hostile tokens (NaN,
infinities, 1e400, 2**64, booleans, text, control and non-UTF-8 bytes), lines dropped, doubled or
cut, columns of the wrong type, JSON values swapped for arbitrary JSON (Kinectron, node-kinect2
body frames as a list, wrapped and as JSON text, Azure Kinect offline_processor), random TOML
documents.
The whole file runs in well under a minute (about 20 s on the 2-core development machine).
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from hardening_helpers import KINECTREADER, KINECTRON, NTU, invoke, short_table
from imitate_eval.cli import describe_failure

#: Examples per reader; ``IMITATE_EVAL_FUZZ_EXAMPLES=2000 pytest tests/test_fuzz.py`` digs deeper.
EXAMPLES = int(os.environ.get("IMITATE_EVAL_FUZZ_EXAMPLES", "60"))
FUZZ = settings(max_examples=EXAMPLES, deadline=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])

#: Tokens an attacker puts where a number belongs.
HOSTILE = ["", " ", "nan", "NaN", "inf", "-inf", "Infinity", "1e400", "-1e400", "1e300",
           str(2**63), str(2**64), str(-(2**63) - 1), "9" * 40, "0x10", "1,5", "1.5.2", "True",
           "false", "abc", "é", "\x00", "\x1b[31m", '"', "'", "-0", "+1", "1e-320", "3",
           "-1", "0.5", "7"]
_tokens = st.one_of(st.sampled_from(HOSTILE), st.text(max_size=8),
                    st.floats(allow_nan=True, allow_infinity=True).map(repr),
                    st.integers(-(2**70), 2**70).map(str))


def ends_cleanly(call) -> int:
    """Run ``call``; assert it returns, or fails as the CLI would report it: one line of the
    tool's own, exit 1 or 2. Return the exit code."""
    try:
        call()
    except BaseException as exc:  # noqa: BLE001 - judged here, as the CLI's wrapper would
        failure = describe_failure(exc)
        assert failure.expected, f"{type(exc).__name__}: {failure.message}"
        assert failure.exit_code in (1, 2), failure
        assert failure.message and "\n" not in failure.message, failure.message
        return failure.exit_code
    return 0


def cli_ends_cleanly(*args: object, codes=(0, 1)) -> int:
    result = invoke(*args)
    assert result.exit_code in codes, result.output
    assert result.exception is None or isinstance(result.exception, SystemExit), \
        repr(result.exception)
    assert "Traceback" not in result.output and "internal error" not in result.output
    if result.exit_code != 0 and args[0] != "check" or result.exit_code == 2:
        lines = result.output.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("imitate-eval: "), result.output
    return result.exit_code


# --------------------------------------------------------------------------- text damage


@st.composite
def damaged_lines(draw, lines: list[str], separator: str | None) -> bytes:
    """``lines`` with a few tokens replaced and lines dropped, doubled, cut or inserted."""
    lines = list(lines)
    for _ in range(draw(st.integers(1, 4))):
        i = draw(st.integers(0, len(lines) - 1))
        action = draw(st.sampled_from(["token", "token", "token", "drop", "double", "cut",
                                       "blank", "insert"]))
        if action == "token":
            fields = lines[i].split(separator) or [""]
            k = draw(st.integers(0, len(fields) - 1))
            fields[k] = draw(_tokens)
            lines[i] = (separator or " ").join(fields)
        elif action == "drop" and len(lines) > 1:
            del lines[i]
        elif action == "double":
            lines.insert(i, lines[i])
        elif action == "cut":
            lines[i] = lines[i][: draw(st.integers(0, len(lines[i])))]
        elif action == "blank":
            lines.insert(i, "")
        else:
            lines.insert(i, draw(_tokens))
    data = "\n".join(lines).encode("utf-8", "surrogatepass")
    if draw(st.booleans()):  # a few raw bytes somewhere: NUL, invalid UTF-8, a BOM
        at = draw(st.integers(0, len(data)))
        data = data[:at] + draw(st.sampled_from([b"\xff", b"\xc3", b"\x00", b"\xef\xbb\xbf",
                                                 b"\r", b"\xe9t\xe9"])) + data[at:]
    return data


SESSION_CSV = short_table(4).to_csv(index=False).splitlines()


@FUZZ
@given(data=damaged_lines(SESSION_CSV, ","), suffix=st.sampled_from([".csv", ".csv.gz"]))
def test_session_csv(data, suffix):
    import gzip

    from imitate_eval.ingest import read_session

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / f"s{suffix}"
        path.write_bytes(gzip.compress(data) if suffix == ".csv.gz" else data)
        ends_cleanly(lambda: read_session(path))


@FUZZ
@given(data=damaged_lines(NTU.read_text().splitlines(), None))
def test_ntu_skeleton(data):
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "n.skeleton"
        path.write_bytes(data)
        cli_ends_cleanly("import", path, "--out", Path(tmp) / "s.parquet")


@FUZZ
@given(data=damaged_lines(KINECTREADER.read_text().splitlines(), ","))
def test_kinectreader_csv(data):
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "k.csv"
        path.write_bytes(data)
        cli_ends_cleanly("import", path, "--out", Path(tmp) / "s.parquet")


# --------------------------------------------------------------------------- Parquet


def _objects(n: int, value) -> np.ndarray:
    """An object array of n references to ``value`` (a list or a record per cell)."""
    out = np.empty(n, dtype=object)
    for i in range(n):
        out[i] = value
    return out


def _columns_of_any_type(n: int):
    """Arrays of n values of a type a Parquet column may have."""
    return st.one_of(
        arrays(np.float64, n, elements=st.floats(allow_nan=True, allow_infinity=True)),
        arrays(np.int64, n), arrays(np.uint64, n), arrays(np.int8, n), arrays(np.bool_, n),
        arrays(np.float32, n, elements=st.floats(width=32)),
        st.lists(st.one_of(st.none(), st.text(max_size=5), st.sampled_from(HOSTILE)),
                 min_size=n, max_size=n).map(lambda v: np.array(v, dtype=object)),
        st.just(pd.to_datetime(np.arange(n), unit="s").to_numpy()),
        st.builds(lambda: _objects(n, [1.0, 2.0])),
        st.builds(lambda: _objects(n, {"x": 1.0})),
        st.just(np.full(n, None, dtype=object)),
    )


@st.composite
def damaged_tables(draw) -> pd.DataFrame:
    n = draw(st.integers(0, 5))
    table = short_table(max(n, 1)).iloc[:n].reset_index(drop=True)
    names = list(table.columns)
    for _ in range(draw(st.integers(1, 4))):
        name = draw(st.sampled_from(names + ["body_id", "true_HeadYaw", "head_yaw"]))
        if draw(st.integers(0, 5)) == 0:
            table = table.drop(columns=[name], errors="ignore")
        else:
            table[name] = draw(_columns_of_any_type(n))
    return table


@FUZZ
@given(table=damaged_tables(), duplicate=st.booleans(), cut=st.integers(0, 3))
def test_session_parquet(table, duplicate, cut):
    import pyarrow as pa
    import pyarrow.parquet as pq

    from imitate_eval.ingest import read_session

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "s.parquet"
        try:
            arrow = pa.Table.from_pandas(table, preserve_index=False)
        except (pa.ArrowException, TypeError, ValueError, OverflowError):
            return  # pyarrow cannot write it: no such file can exist
        if duplicate and arrow.num_columns:
            arrow = pa.table(arrow.columns + [arrow.column(0)],
                             names=arrow.column_names + [arrow.column_names[0]])
        pq.write_table(arrow, path)
        if cut:  # a file cut short
            path.write_bytes(path.read_bytes()[: -cut * 97])
        ends_cleanly(lambda: read_session(path))


# --------------------------------------------------------------------------- JSON


json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**70), 2**70)
    | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=6),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=6), inner,
                                                                max_size=3),
    max_leaves=8)


def _paths(value, prefix=()):
    """Every path into a JSON value, the value itself first."""
    yield prefix
    if isinstance(value, dict):
        for key, item in value.items():
            yield from _paths(item, (*prefix, key))
    elif isinstance(value, list):
        for i, item in enumerate(value):
            yield from _paths(item, (*prefix, i))


def _replace(value, path, new):
    if not path:
        return new
    value[path[0]] = _replace(value[path[0]], path[1:], new)
    return value


def _edited(document, edits):
    """A copy of a JSON document with each (path, value) edit applied where it still fits."""
    document = json.loads(json.dumps(document))
    for path, new in edits:
        try:
            document = _replace(document, path, new)
        except (KeyError, IndexError, TypeError):
            pass  # an earlier edit removed that place
    return document


def _json_edits(document):
    return st.lists(st.tuples(st.sampled_from(list(_paths(document))), json_values),
                    min_size=1, max_size=3)


KINECTRON_RECORDS = json.loads(KINECTRON.read_text())
NODE_KINECT2_FRAMES = json.loads((KINECTRON.parent / "node_kinect2_frames.json").read_text())
AZURE_DOCUMENT = json.loads((KINECTRON.parent / "azure_offline.json").read_text())
AZURE_CSV = (KINECTRON.parent / "azure_bodies.csv").read_text().splitlines()


def _imports_cleanly(name: str, content: str | bytes, *args: str) -> None:
    """``imitate-eval import`` of a file ``name`` holding ``content`` ends cleanly."""
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / name
        path.write_bytes(content if isinstance(content, bytes) else content.encode())
        cli_ends_cleanly("import", path, "--out", Path(tmp) / "s.parquet", *args)


@FUZZ
@given(edits=_json_edits(KINECTRON_RECORDS))
def test_kinectron_json(edits):
    _imports_cleanly("k.json", json.dumps(_edited(KINECTRON_RECORDS, edits)))


@FUZZ
@given(edits=_json_edits(NODE_KINECT2_FRAMES), wrap=st.sampled_from(["list", "object", "text"]),
       fps=st.sampled_from([None, "30"]))
def test_node_kinect2_json(edits, wrap, fps):
    frames = _edited(NODE_KINECT2_FRAMES, edits)
    document = {"list": frames, "object": {"bodyFrames": frames},
                "text": {"bodyFrames": json.dumps(frames)}}[wrap]
    _imports_cleanly("n.json", json.dumps(document), *(("--fps", fps) if fps else ()))


@FUZZ
@given(edits=_json_edits(AZURE_DOCUMENT))
def test_azure_kinect_json(edits):
    _imports_cleanly("a.json", json.dumps(_edited(AZURE_DOCUMENT, edits)))


@FUZZ
@given(data=damaged_lines(AZURE_CSV, ","))
def test_azure_kinect_csv(data):
    _imports_cleanly("a.csv", data)


# --------------------------------------------------------------------------- configuration


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, float):
        return "nan" if math.isnan(value) else ("inf" if value > 0 else "-inf") \
            if math.isinf(value) else repr(value)
    if isinstance(value, int):
        return str(value)
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    return json.dumps(value)  # a basic TOML string


SECTIONS = ["mapping", "loops", "modes", "gait", "balance", "nope"]
KEYS = ["inferred_policy", "degenerate_sin", "motion_loop_frames", "h0_m", "consecutive_loops",
        "dt_s", "support_polygon", "step_duration_s", "omega0_rad", "bogus"]
toml_scalars = (st.booleans() | st.integers(-(2**63), 2**63 - 1)
                | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=6)
                | st.sampled_from(["use", "hold", "fsr", "sole"]))


@FUZZ
@given(document=st.dictionaries(st.sampled_from(SECTIONS), st.dictionaries(
    st.sampled_from(KEYS), toml_scalars | st.lists(toml_scalars, max_size=2), max_size=4),
    max_size=4), garbage=st.one_of(st.none(), st.binary(max_size=20), st.text(max_size=20)))
def test_config_toml(document, garbage):
    from imitate_eval.config import load_config

    text = "".join(f"[{section}]\n" + "".join(f"{key} = {_toml_value(value)}\n"
                                               for key, value in values.items())
                   for section, values in document.items())
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "c.toml"
        data = text.encode()
        if isinstance(garbage, str):
            data += garbage.encode("utf-8", "surrogatepass")
        elif isinstance(garbage, bytes):
            data = garbage + data
        path.write_bytes(data)
        ends_cleanly(lambda: load_config(path))


# --------------------------------------------------------------------------- golden folders


def _run_folder(folder: Path) -> None:
    folder.mkdir()
    pd.DataFrame({"frame": np.arange(4), "time_s": np.arange(4) / 30.0, "valid": [True] * 4,
                  "mode": ["double"] * 4, "wbf": [0.9, 0.8, np.nan, 0.7]}
                 ).to_parquet(folder / "frames.parquet", index=False)
    (folder / "joint_errors.csv").write_text(
        "joint,mean_abs_error_rad,max_abs_error_rad,max_phase\nLKneePitch,0.1,0.3,D\n"
        "RKneePitch,0.2,0.4,S\n")
    (folder / "summary.json").write_text(json.dumps(
        {"session": "a.parquet", "frames": 4, "mean_wbf": 0.8, "frames_by_mode": {"double": 4},
         "settings": {"modes": {"h0_m": 0.05}}}))


@FUZZ
@given(which=st.sampled_from(["frames", "errors", "summary"]), side=st.booleans(),
       data=st.data())
def test_golden_folders(which, side, data):
    with tempfile.TemporaryDirectory() as tmp:
        run, gold = Path(tmp) / "run", Path(tmp) / "gold"
        _run_folder(run)
        _run_folder(gold)
        target = gold if side else run
        if which == "errors":
            lines = (target / "joint_errors.csv").read_text().splitlines()
            (target / "joint_errors.csv").write_bytes(data.draw(damaged_lines(lines, ",")))
        elif which == "summary":
            summary = json.loads((target / "summary.json").read_text())
            place = data.draw(st.sampled_from(list(_paths(summary))))
            summary = _replace(summary, place, data.draw(json_values))
            (target / "summary.json").write_text(json.dumps(summary))
        else:
            frames = pd.read_parquet(target / "frames.parquet")
            name = data.draw(st.sampled_from([*frames.columns, "extra"]))
            if data.draw(st.booleans()):
                frames = frames.drop(columns=[name], errors="ignore")
            else:
                frames[name] = data.draw(_columns_of_any_type(len(frames)))
            try:
                frames.to_parquet(target / "frames.parquet", index=False)
            except Exception:  # noqa: BLE001 - pyarrow cannot write it: no such file exists
                return
        cli_ends_cleanly("check", run, "--golden", gold, codes=(0, 1, 2))
