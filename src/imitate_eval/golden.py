"""Golden outputs: compare a run directory with a reference one (``imitate-eval check``).

A run matches its golden folder when ``frames.parquet`` agrees column by column,
``joint_errors.csv`` row by row and ``summary.json`` figure by figure, each within an absolute
tolerance. Wall-clock timings and library versions are ignored. Tolerances are per column,
chosen by the first matching glob pattern; the defaults are far below anything a user would call
a change in behaviour and far above the floating-point noise between platforms (BLAS kernels,
summation order).

``python -m imitate_eval.golden regenerate`` rewrites ``tests/golden/`` from the shipped sessions;
it is the deliberate act behind ``nox -s golden`` and prints what moved.
"""

from __future__ import annotations

import fnmatch
import json
import math
import shutil
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from .errors import ImitateEvalError, RunDirectoryError
from .ingest import brief
from .pipeline import TIMING_KEYS

GOLDEN_FILES = ("frames.parquet", "joint_errors.csv", "summary.json")

#: (pattern, absolute tolerance); first match wins. Angles in rad, lengths in m, indices unitless.
DEFAULT_TOLERANCES: tuple[tuple[str, float], ...] = (
    ("frame", 0.0),
    ("time_s", 1e-9),
    ("target_*", 1e-6),
    ("human_*", 1e-6),
    ("true_*", 1e-9),
    ("robot_*", 1e-5),
    ("wbf*", 1e-5),
    ("llf*", 1e-5),
    ("com_*", 1e-5),
    # Second differences of the COM over 1/30 s: a COM within 1e-5 m moves the ZMP ~1e-3 m.
    ("zmp_*", 1e-3),
    ("min_zmp_margin_m", 1e-3),
    ("max_zmp_outside_m", 1e-3),
    ("base_*", 1e-5),
    ("foot_height_diff_m", 1e-9),
    ("*_error_rad", 1e-5),
    ("*", 1e-6),
)

#: summary.json keys that are not compared: timings and the environment.
IGNORED_SUMMARY_KEYS = (*TIMING_KEYS, "versions")


class GoldenInputError(RunDirectoryError):
    """A run or golden folder cannot be compared (missing file, different frames)."""

    exit_code = 2


#: summary.json keys compared by the session's content (frames.parquet), not by name: the
#: same session converted to another format, or renamed, must stay comparable.
SESSION_NAME_KEY = "session"
#: summary.json figures that are numbers (or null where undefined) in every run.
NUMERIC_SUMMARY_KEYS = ("frames", "valid_frames", "mean_wbf", "mean_llf", "min_wbf", "min_llf",
                        "com_outside_support_steps")
#: joint_errors.csv columns that hold text; every other column holds numbers.
TEXT_JOINT_COLUMNS = ("joint", "max_phase", "role")
#: summary.json section of the run's settings: its differences are listed first, since the
#: other differences usually follow from them.
SETTINGS_KEY = "settings"


def _plain(value: object) -> object:
    """A numpy scalar as the Python value it holds (``np.False_`` -> ``False``)."""
    return value.item() if isinstance(value, np.generic) else value


def _shown(value: object) -> str:
    text = repr(_plain(value))
    return text if len(text) <= 60 else text[:57] + "..."


@dataclass(frozen=True)
class Difference:
    """One column, joint or figure that moved beyond its tolerance."""

    file: str
    item: str
    max_abs_diff: float
    tolerance: float
    where: str

    @property
    def is_setting(self) -> bool:
        return self.file == "summary.json" and self.item.startswith(f"{SETTINGS_KEY}.")

    def describe(self) -> str:
        if math.isnan(self.max_abs_diff):  # a structural difference: no distance to give
            return f"{self.file}: {self.item}: {self.where}"
        diff = "differs" if math.isinf(self.max_abs_diff) else f"moved by {self.max_abs_diff:.3g}"
        return f"{self.file}: {self.item} {diff} (tolerance {self.tolerance:g}) {self.where}"


@dataclass(frozen=True)
class CheckResult:
    differences: list[Difference] = field(default_factory=list)
    compared: int = 0
    #: columns, joints or figures the run has and the golden folder has not: reported, not
    #: failed (a newer version of the tool may add outputs; what the golden run had must not
    #: move).
    new_items: list[str] = field(default_factory=list)
    #: facts worth knowing that are no difference (the session file's name, for one).
    notes: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.differences

    @property
    def ordered(self) -> list[Difference]:
        """Changed settings first (they explain the rest), then in file order."""
        return ([d for d in self.differences if d.is_setting]
                + [d for d in self.differences if not d.is_setting])

    def describe(self) -> str:
        if self.ok:
            text = f"matches the golden outputs ({self.compared} columns and figures compared)"
        else:
            lines = [f"{len(self.differences)} of {self.compared} compared items moved:"]
            settings = sum(d.is_setting for d in self.differences)
            if settings:
                lines.append(f"  the run's settings differ ({settings}); the differences after "
                             f"them may follow from them")
            lines += [f"  {d.describe()}" for d in self.ordered]
            text = "\n".join(lines)
        if self.new_items:
            text += f"\n  not in the golden outputs, not compared: {', '.join(self.new_items)}"
        for note in self.notes:
            text += f"\n  note: {note}"
        return text


def parse_tolerances(specs: list[str] | None) -> tuple[tuple[str, float], ...]:
    """``["robot_*=1e-4", "wbf=0.01"]`` -> patterns put before the defaults."""
    extra = []
    for spec in specs or []:
        pattern, sep, value = spec.partition("=")
        try:
            tolerance = float(value)
        except ValueError:
            tolerance = -1.0
        if not sep or not pattern or not tolerance >= 0:
            raise GoldenInputError(f"--tol {spec!r}: expected COLUMN=VALUE with a value >= 0, "
                                   f"e.g. robot_*=1e-4")
        extra.append((pattern.strip(), tolerance))
    return tuple(extra) + DEFAULT_TOLERANCES


def tolerance_for(name: str, tolerances) -> float:
    for pattern, tolerance in tolerances:
        if fnmatch.fnmatchcase(name, pattern):
            return tolerance
    return 0.0


def _frames_where(frames: np.ndarray, bad: np.ndarray) -> str:
    hits = frames[bad]
    shown = ", ".join(str(_plain(f)) for f in hits[:5])
    more = f" and {len(hits) - 5} more" if len(hits) > 5 else ""
    return f"in {len(hits)} frame(s): {shown}{more}"


def _is_number_column(column: pd.Series) -> bool:
    return pd.api.types.is_numeric_dtype(column) and not pd.api.types.is_bool_dtype(column)


def _abs_differences(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """|a - b| elementwise; 0 where both are equal (infinities too) or both NaN, inf where only
    one side is NaN (a number against NaN is a difference, whatever the tolerance)."""
    with np.errstate(invalid="ignore", over="ignore"):
        diff = np.abs(a - b)
    same = (a == b) | (np.isnan(a) & np.isnan(b))
    return np.where(same, 0.0, np.where(np.isnan(diff), np.inf, diff))


def _compare_column(file: str, name: str, run: pd.Series, gold: pd.Series, frames: np.ndarray,
                    tolerance: float) -> Difference | None:
    if _is_number_column(gold) and _is_number_column(run):
        diff = _abs_differences(run.to_numpy(dtype=float), gold.to_numpy(dtype=float))
        bad = diff > tolerance
        if bad.any():
            return Difference(file, name, float(diff.max()), tolerance, _frames_where(frames, bad))
        return None
    bad = (run.astype(str).to_numpy() != gold.astype(str).to_numpy())
    if bad.any():
        first = np.flatnonzero(bad)[0]
        return Difference(file, name, math.inf, 0.0,
                          f"{_frames_where(frames, bad)} (first: {_shown(gold.iloc[first])} -> "
                          f"{_shown(run.iloc[first])})")
    return None


def _side(path: Path, golden: bool) -> str:
    return f"{path.name} of the {'golden outputs' if golden else 'run'}"


def _read(path: Path, golden: bool) -> object:
    """A run's or golden folder's file, read and checked; GoldenInputError (exit 2) naming the
    file and the field otherwise."""
    if not path.exists():
        raise GoldenInputError(f"{path.name} is missing", path=path.parent)
    try:
        if path.suffix == ".parquet":
            data: object = pd.read_parquet(path)
        elif path.suffix == ".csv":
            data = pd.read_csv(path)
        else:
            data = json.loads(path.read_text(encoding="utf-8"))
    except Exception as exc:  # noqa: BLE001 - a corrupt file is an input error, not a crash
        raise GoldenInputError(f"cannot read {_side(path, golden)}: {brief(exc)}",
                               path=path.parent) from None
    problem = {"frames.parquet": _frames_problem, "joint_errors.csv": _joint_errors_problem,
               "summary.json": _summary_problem}[path.name](data)
    if problem:
        raise GoldenInputError(f"{_side(path, golden)}: {problem}", path=path.parent)
    return data


def _frames_problem(frames: pd.DataFrame) -> str | None:
    names = list(frames.columns)
    repeated = sorted({str(n) for n in names if names.count(n) > 1})
    if repeated:
        return f"column {repeated[0]} appears more than once"
    if "frame" not in frames.columns:
        return "no column frame (the frame numbers, which the comparison aligns rows by)"
    frame = frames["frame"]
    if not pd.api.types.is_integer_dtype(frame):
        return f"column frame holds {frame.dtype} values, not whole frame numbers"
    return None


def _first_text_cell(column: pd.Series) -> int | None:
    numbers = pd.to_numeric(column, errors="coerce")
    bad = np.flatnonzero(numbers.isna().to_numpy() & column.notna().to_numpy())
    return int(bad[0]) if bad.size else None


def _joint_errors_problem(table: pd.DataFrame) -> str | None:
    if "joint" not in table.columns:
        return "no column joint (the joint names, which the comparison aligns rows by)"
    names = table["joint"].astype(str).tolist()
    repeated = [n for n in dict.fromkeys(names) if names.count(n) > 1]
    if repeated:
        return f"joint {repeated[0]} appears more than once"
    for column in table.columns:
        if column in TEXT_JOINT_COLUMNS or _is_number_column(table[column]):
            continue
        if pd.api.types.is_bool_dtype(table[column]):
            return f"column {column} holds true/false values, not numbers"
        i = _first_text_cell(table[column])
        if i is not None:
            return (f"column {column}, joint {names[i]}: {_shown(table[column].iloc[i])} is not "
                    f"a number")
    return None


def _summary_problem(summary: object) -> str | None:
    if not isinstance(summary, dict):
        return f"not a JSON object of figures (it holds a {type(summary).__name__})"
    for key in NUMERIC_SUMMARY_KEYS:
        value = summary.get(key)
        if key in summary and value is not None and (isinstance(value, bool)
                                                     or not isinstance(value, int | float)):
            return f"figure {key}: {_shown(value)} is not a number"
    return None


def _compare_frames(run: pd.DataFrame, gold: pd.DataFrame, tolerances, result: list,
                    new_items: list) -> int:
    if len(run) != len(gold) or not np.array_equal(run["frame"].to_numpy(),
                                                    gold["frame"].to_numpy()):
        raise GoldenInputError(f"the run has {len(run)} frames and the golden run {len(gold)}; "
                               "the frame numbers differ, so the runs cannot be compared")
    frames = gold["frame"].to_numpy()
    for name in gold.columns:
        if name not in run.columns:
            result.append(Difference("frames.parquet", name, math.nan, 0.0,
                                     "column missing from the run"))
            continue
        diff = _compare_column("frames.parquet", name, run[name], gold[name], frames,
                               tolerance_for(name, tolerances))
        if diff is not None:
            result.append(diff)
    new_items.extend(f"frames.parquet {name}" for name in run.columns if name not in gold.columns)
    return len(gold.columns)


def _compare_joint_errors(run: pd.DataFrame, gold: pd.DataFrame, tolerances, result: list,
                          new_items: list) -> int:
    run = run.set_index(run["joint"].astype(str)).drop(columns="joint")
    gold = gold.set_index(gold["joint"].astype(str)).drop(columns="joint")
    compared = 0
    for joint in gold.index:
        if joint not in run.index:
            result.append(Difference("joint_errors.csv", joint, math.nan, 0.0,
                                     "joint missing from the run"))
            continue
        for column in gold.columns:
            compared += 1
            if column not in run.columns:
                continue  # reported once below
            a, b = _plain(run.at[joint, column]), _plain(gold.at[joint, column])
            if column == "max_phase" and _negligible_maximum(run, gold, joint, tolerances):
                continue
            if column in TEXT_JOINT_COLUMNS or isinstance(a, str) or isinstance(b, str):
                if str(a) != str(b):
                    result.append(Difference("joint_errors.csv", f"{joint} {column}", math.inf,
                                             0.0, f"({_shown(b)} -> {_shown(a)})"))
                continue
            tolerance = tolerance_for(column, tolerances)
            d = float(_abs_differences(np.array([float(a)]), np.array([float(b)]))[0])
            if d > tolerance:
                result.append(Difference("joint_errors.csv", f"{joint} {column}", d, tolerance,
                                         f"({float(b):.6g} -> {float(a):.6g})"))
    for column in gold.columns:
        if column not in run.columns:
            result.append(Difference("joint_errors.csv", column, math.nan, 0.0,
                                     "column missing from the run"))
    new_items.extend(f"joint_errors.csv joint {joint}" for joint in run.index
                     if joint not in gold.index)
    new_items.extend(f"joint_errors.csv {column}" for column in run.columns
                     if column not in gold.columns)
    return compared


def _negligible_maximum(run: pd.DataFrame, gold: pd.DataFrame, joint: str, tolerances) -> bool:
    """The phase of a maximum error is noise where that maximum is itself below tolerance."""
    if "max_abs_error_rad" not in gold.columns or "max_abs_error_rad" not in run.columns:
        return False
    tolerance = tolerance_for("max_abs_error_rad", tolerances)
    values = (float(run.at[joint, "max_abs_error_rad"]), float(gold.at[joint, "max_abs_error_rad"]))
    return all(abs(v) <= tolerance for v in values)


def _flatten(data: object, prefix: str = "") -> dict[str, object]:
    """``{"a": {"b": 1}, "c": [2, 3]}`` -> ``{"a.b": 1, "c[0]": 2, "c[1]": 3}``."""
    if isinstance(data, dict):
        flat: dict[str, object] = {}
        for key, value in data.items():
            flat.update(_flatten(value, f"{prefix}.{key}" if prefix else str(key)))
        return flat if flat or not prefix else {prefix: {}}
    if isinstance(data, list):
        flat = {}
        for i, value in enumerate(data):
            flat.update(_flatten(value, f"{prefix}[{i}]"))
        return flat if flat else {prefix: []}
    return {prefix: data}


def _is_number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _compare_summary(run: dict, gold: dict, tolerances, result: list, new_items: list,
                     notes: list) -> int:
    ignored = {*IGNORED_SUMMARY_KEYS, SESSION_NAME_KEY}
    run_flat = _flatten({k: v for k, v in run.items() if k not in ignored})
    gold_flat = _flatten({k: v for k, v in gold.items() if k not in ignored})
    for key, b in gold_flat.items():
        if key not in run_flat:
            result.append(Difference("summary.json", key, math.nan, 0.0,
                                     "figure missing from the run"))
            continue
        a = run_flat[key]
        if _is_number(a) and _is_number(b):
            tolerance = tolerance_for(key, tolerances)
            d = float(_abs_differences(np.array([float(a)]), np.array([float(b)]))[0])
            if d > tolerance:
                result.append(Difference("summary.json", key, d, tolerance, f"({b} -> {a})"))
        elif a != b or type(a) is not type(b):
            result.append(Difference("summary.json", key, math.inf, 0.0,
                                     f"({_shown(b)} -> {_shown(a)})"))
    for key in run_flat:
        if key in gold_flat:
            continue
        top = key.split(".")[0].split("[")[0]
        if top not in gold or top == SETTINGS_KEY:  # a new output, or a new setting
            new_items.append(f"summary.json {key}")
        else:  # inside a figure the golden run has: its content changed
            result.append(Difference("summary.json", key, math.nan, 0.0,
                                     f"only in the run ({_shown(run_flat[key])})"))
    if run.get(SESSION_NAME_KEY) != gold.get(SESSION_NAME_KEY):
        notes.append(f"session file {gold.get(SESSION_NAME_KEY)!s} in the golden outputs, "
                     f"{run.get(SESSION_NAME_KEY)!s} in the run; compared by content")
    return len(gold_flat)


def check_run(run_dir: str | Path, golden_dir: str | Path,
              tolerances: tuple[tuple[str, float], ...] = DEFAULT_TOLERANCES) -> CheckResult:
    """Compare the files of ``run_dir`` with those of ``golden_dir``.

    Raises:
        GoldenInputError: (exit 2) a folder or file is missing or malformed (named, with the
            column, joint or figure at fault), or the runs have different frames.
    """
    run_dir, golden_dir = Path(run_dir), Path(golden_dir)
    for folder in (run_dir, golden_dir):
        if not folder.is_dir():
            raise GoldenInputError("no such run directory", path=folder)
    run = {name: _read(run_dir / name, golden=False) for name in GOLDEN_FILES}
    gold = {name: _read(golden_dir / name, golden=True) for name in GOLDEN_FILES}
    differences: list[Difference] = []
    new_items: list[str] = []
    notes: list[str] = []
    compared = _compare_frames(run["frames.parquet"], gold["frames.parquet"], tolerances,
                               differences, new_items)
    compared += _compare_joint_errors(run["joint_errors.csv"], gold["joint_errors.csv"],
                                      tolerances, differences, new_items)
    compared += _compare_summary(run["summary.json"], gold["summary.json"], tolerances,
                                 differences, new_items, notes)
    return CheckResult(differences, compared, new_items, notes)


def shipped_sessions(datasets_dir: str | Path) -> dict[str, Path]:
    """``stem -> file`` for every session shipped under ``datasets_dir`` (any depth)."""
    from .session import SESSION_SUFFIXES, session_stem

    found: dict[str, Path] = {}
    for path in sorted(Path(datasets_dir).rglob("*")):
        if path.is_file() and path.name.lower().endswith(SESSION_SUFFIXES):
            stem = session_stem(path)
            if stem in found:
                raise ImitateEvalError(f"two shipped sessions share the stem {stem!r}: "
                                       f"{found[stem]} and {path}")
            found[stem] = path
    return found


def regenerate(datasets_dir: str | Path, golden_root: str | Path) -> list[str]:
    """Map every shipped session and store its golden outputs; return what changed."""
    import tempfile

    from .pipeline import run_map

    golden_root = Path(golden_root)
    report = []
    for stem, path in shipped_sessions(datasets_dir).items():
        with tempfile.TemporaryDirectory() as tmp:
            run_dir = Path(tmp) / stem
            run_map(path, out=run_dir, figures=False)   # the golden files are tables
            target = golden_root / stem
            if target.exists():
                try:
                    outcome = check_run(run_dir, target).describe()
                except GoldenInputError as exc:
                    outcome = f"not comparable: {exc.one_line()}"
                report.append(f"{stem}: {outcome}")
            else:
                report.append(f"{stem}: new golden folder")
            target.mkdir(parents=True, exist_ok=True)
            for name in GOLDEN_FILES:
                shutil.copyfile(run_dir / name, target / name)
            # timings and versions are never compared: leaving them out keeps diffs clean
            summary = json.loads((target / "summary.json").read_text(encoding="utf-8"))
            for key in IGNORED_SUMMARY_KEYS:
                summary.pop(key, None)
            (target / "summary.json").write_text(json.dumps(summary, indent=2, sort_keys=True)
                                                 + "\n", encoding="utf-8")
    return report


def main(argv: list[str] | None = None) -> int:
    import argparse

    parser = argparse.ArgumentParser(prog="python -m imitate_eval.golden")
    sub = parser.add_subparsers(dest="command", required=True)
    regen = sub.add_parser("regenerate", help="rewrite the golden folders from shipped sessions")
    regen.add_argument("--datasets", default="datasets")
    regen.add_argument("--golden", default="tests/golden")
    args = parser.parse_args(argv)
    for line in regenerate(args.datasets, args.golden):
        print(line)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
