"""imitate-eval check: comparisons of run directories, and the project's own golden regression."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from imitate_eval.cli import app
from imitate_eval.golden import (
    GOLDEN_FILES,
    GoldenInputError,
    check_run,
    parse_tolerances,
    shipped_sessions,
)

REPO = Path(__file__).resolve().parents[1]


def make_run(folder: Path, n: int = 20) -> Path:
    """A small hand-made run directory in the contract's format."""
    folder.mkdir(parents=True)
    t = np.arange(n) / 30.0
    frames = pd.DataFrame({
        "frame": np.arange(n), "time_s": t,
        "mode": ["double"] * (n // 2) + ["single"] * (n - n // 2),
        "support": ["both"] * (n // 2) + ["right"] * (n - n // 2),
        "valid": np.ones(n, bool),
        "target_LShoulderPitch": np.sin(t), "robot_LShoulderPitch": np.sin(t) * 0.99,
        "target_RKneePitch": 0.1 + t, "robot_RKneePitch": 0.1 + t,
        "wbf": np.full(n, 0.97), "llf": np.full(n, 0.99),
    })
    frames.to_parquet(folder / "frames.parquet", index=False)
    pd.DataFrame({"joint": ["LShoulderPitch", "RKneePitch"],
                  "mean_abs_error_rad": [0.01, 0.0], "max_abs_error_rad": [0.02, 0.0],
                  "max_phase": ["S", "D"]}).to_csv(folder / "joint_errors.csv", index=False)
    (folder / "summary.json").write_text(json.dumps(
        {"frames": n, "valid_frames": n, "robot": "nao", "mean_wbf": 0.97, "min_wbf": 0.97,
         "mapping_us_per_frame": 0.8, "versions": {"numpy": "x"}}))
    return folder


def test_identical_runs_pass(tmp_path):
    a = make_run(tmp_path / "a")
    b = tmp_path / "b"
    shutil.copytree(a, b)
    result = check_run(a, b)
    assert result.ok, result.describe()
    assert result.compared > 10


def test_timings_and_versions_are_ignored(tmp_path):
    a = make_run(tmp_path / "a")
    b = make_run(tmp_path / "b")
    summary = json.loads((b / "summary.json").read_text())
    summary["mapping_us_per_frame"] = 99.0
    summary["versions"] = {"numpy": "y"}
    (b / "summary.json").write_text(json.dumps(summary))
    assert check_run(b, a).ok


def test_a_shifted_joint_fails_and_is_named_with_its_frames(tmp_path):
    gold = make_run(tmp_path / "gold")
    run = make_run(tmp_path / "run")
    frames = pd.read_parquet(run / "frames.parquet")
    frames.loc[5:7, "robot_RKneePitch"] += 1e-3
    frames.to_parquet(run / "frames.parquet", index=False)
    result = check_run(run, gold)
    assert not result.ok
    [moved] = result.differences
    assert moved.item == "robot_RKneePitch"
    assert moved.max_abs_diff == pytest.approx(1e-3)
    assert "3 frame(s): 5, 6, 7" in moved.where
    # a looser tolerance for that column lets it pass
    assert check_run(run, gold, parse_tolerances(["robot_R*=2e-3"])).ok


def test_mode_change_and_joint_error_change_are_reported(tmp_path):
    gold = make_run(tmp_path / "gold")
    run = make_run(tmp_path / "run")
    frames = pd.read_parquet(run / "frames.parquet")
    frames.loc[9, "mode"] = "switch"
    frames.to_parquet(run / "frames.parquet", index=False)
    errors = pd.read_csv(run / "joint_errors.csv")
    errors.loc[0, "max_phase"] = "*"
    errors.to_csv(run / "joint_errors.csv", index=False)
    items = {d.item for d in check_run(run, gold).differences}
    assert items == {"mode", "LShoulderPitch max_phase"}


def test_new_columns_are_reported_but_missing_ones_fail(tmp_path):
    gold = make_run(tmp_path / "gold")
    run = make_run(tmp_path / "run")
    frames = pd.read_parquet(run / "frames.parquet")
    frames["walk_dx_m"] = 0.0
    frames.to_parquet(run / "frames.parquet", index=False)
    result = check_run(run, gold)
    assert result.ok and "walk_dx_m" in result.describe()
    frames = frames.drop(columns=["llf"])
    frames.to_parquet(run / "frames.parquet", index=False)
    [missing] = check_run(run, gold).differences
    assert missing.describe() == "frames.parquet: llf: column missing from the run"


def test_phase_of_a_negligible_maximum_is_not_compared(tmp_path):
    gold = make_run(tmp_path / "gold")
    run = make_run(tmp_path / "run")
    errors = pd.read_csv(run / "joint_errors.csv")
    # RKneePitch never differs (max 0): which phase holds its "maximum" is arbitrary
    errors.loc[1, ["max_abs_error_rad", "max_phase"]] = [2e-24, "S"]
    errors.to_csv(run / "joint_errors.csv", index=False)
    assert check_run(run, gold).ok
    errors.loc[1, "max_abs_error_rad"] = 0.3
    errors.to_csv(run / "joint_errors.csv", index=False)
    items = {d.item for d in check_run(run, gold).differences}
    assert items == {"RKneePitch max_abs_error_rad", "RKneePitch max_phase"}


def test_missing_file_and_different_frames_are_clear_errors(tmp_path):
    gold = make_run(tmp_path / "gold")
    run = make_run(tmp_path / "run")
    (run / "joint_errors.csv").unlink()
    with pytest.raises(GoldenInputError, match="joint_errors.csv is missing"):
        check_run(run, gold)
    short = make_run(tmp_path / "short", n=10)
    with pytest.raises(GoldenInputError, match="10 frames and the golden run 20"):
        check_run(short, gold)


def test_cli_exit_codes(tmp_path):
    gold = make_run(tmp_path / "gold")
    run = make_run(tmp_path / "run")
    runner = CliRunner()
    ok = runner.invoke(app, ["check", str(run), "--golden", str(gold)])
    assert ok.exit_code == 0, ok.output
    frames = pd.read_parquet(run / "frames.parquet")
    frames["wbf"] -= 0.01
    frames.to_parquet(run / "frames.parquet", index=False)
    moved = runner.invoke(app, ["check", str(run), "--golden", str(gold)])
    assert moved.exit_code == 1
    assert "wbf moved by 0.01" in moved.output
    (run / "summary.json").unlink()
    broken = runner.invoke(app, ["check", str(run), "--golden", str(gold)])
    assert broken.exit_code == 2
    assert "summary.json is missing" in broken.output
    assert "Traceback" not in broken.output
    bad_tol = runner.invoke(app, ["check", str(run), "--golden", str(gold), "--tol", "wbf"])
    assert bad_tol.exit_code == 2 and "COLUMN=VALUE" in bad_tol.output


SHIPPED = shipped_sessions(REPO / "datasets")


def test_every_shipped_session_has_a_golden_folder():
    assert SHIPPED, "datasets/ ships no session"
    missing = [stem for stem in SHIPPED if not (REPO / "tests" / "golden" / stem).is_dir()]
    assert not missing, f"no golden folder for {missing}: run `nox -s golden`"


@pytest.mark.parametrize("stem", sorted(SHIPPED))
def test_shipped_session_matches_its_golden_outputs(stem, tmp_path):
    from imitate_eval.pipeline import run_map

    golden = REPO / "tests" / "golden" / stem
    if not golden.is_dir():
        pytest.fail(f"no golden folder for {stem}")
    run_dir = tmp_path / stem
    run_map(SHIPPED[stem], out=run_dir, figures=False)   # the tables; figures: test_report
    for name in GOLDEN_FILES:
        assert (run_dir / name).exists()
    result = check_run(run_dir, golden)
    assert result.ok, result.describe()
    # the balancer kept the centre of mass inside the support polygon in every step
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["com_outside_support_steps"] == 0
    assert summary["balancer_steps"] > 0 and summary["min_com_margin_m"] > 0
    # no requested mode's episode is shorter than the three-loop minimum (the last may be cut by
    # the end); a "switch" lasts as long as its motion does (a swing foot already level and low
    # lands in a frame or two)
    mode = pd.read_parquet(run_dir / "frames.parquet", columns=["mode"])["mode"].to_numpy()
    changes = np.flatnonzero(mode[1:] != mode[:-1]) + 1
    lengths = np.diff(np.concatenate([[0], changes]))
    starts = np.concatenate([[0], changes])[:-1].astype(int)
    requested = mode[starts] != "switch"
    assert (lengths[requested] >= 3).all(), list(zip(mode[starts], lengths, strict=True))
