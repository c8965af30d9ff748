"""A run's figures from its frames' columns as arrays (``RunResult.columns``) and from the
frames table read back from its file are the same, to the last bit.

The pipeline and the batch rows read numpy columns (pandas costs ~50 us per column it hands
out); ``imitate-eval report`` and ``check`` read the DataFrame of frames.parquet. Every function
that takes "a frames table or its columns" must not tell them apart.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from imitate_eval import compare, pipeline, report, zmp
from imitate_eval.batch import result_row
from imitate_eval.robot import load_robot
from imitate_eval.synth import synthesize


@pytest.fixture(scope="module")
def experiment_run(tmp_path_factory):
    """A short experiment 1 with noise (double and single support, the switches between them)
    and its frames.parquet read back."""
    session = synthesize("experiment1", "average", noise=True, seed=2,
                         duration_scale=0.5).session
    result = pipeline.run_pipeline(session, load_robot("nao"))
    path = tmp_path_factory.mktemp("walk") / "frames.parquet"
    result.frames.to_parquet(path, index=False)
    return result, pd.read_parquet(path)


def same(a, b) -> bool:
    """Equal to the last bit (NaN where NaN), through nested rows, tuples and dicts."""
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, list | tuple):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, float) and isinstance(b, float):
        return (math.isnan(a) and math.isnan(b)) or (a == b and math.copysign(1, a) ==
                                                     math.copysign(1, b))
    return type(a) is type(b) and a == b


def test_the_columns_are_the_frames_table(experiment_run):
    result, _ = experiment_run
    assert list(result.columns) == list(result.frames.columns)
    for name, values in result.columns.items():
        kept = result.frames[name].to_numpy()
        if values.dtype.kind == "f":
            assert kept.tobytes() == values.tobytes(), name
        else:
            assert kept.tolist() == values.tolist(), name
    assert set(result.frames["mode"]) == {"double", "switch", "single"}


def test_figures_of_the_columns_equal_those_of_the_table(experiment_run):
    result, table = experiment_run
    columns = result.columns
    for function in (report.joint_error_rows, report.truth_error_rows, compare.joint_errors,
                     pipeline.truth_errors, zmp.zmp_summary, pipeline.evaluated_mask):
        a, b = function(columns), function(table)
        if isinstance(a, np.ndarray):
            assert np.array_equal(a, b), function.__name__
        else:
            assert same(a, b), function.__name__
    evaluation = result.config.evaluation
    assert np.array_equal(pipeline.evaluated_frames(columns, evaluation),
                          pipeline.evaluated_frames(table, evaluation))
    args = (result.session, result.robot, result.config, result.variant, result.mapping,
            result.simulation)
    by_columns, by_table = pipeline.summarize(*args, columns), pipeline.summarize(*args, table)
    for key in pipeline.TIMING_KEYS:
        by_columns.pop(key), by_table.pop(key)
    assert same(by_columns, by_table)


def test_the_tables_are_their_rows(experiment_run):
    _, table = experiment_run
    for rows, frame, names in ((report.joint_error_rows, report.joint_error_table,
                                report.JOINT_ERROR_COLUMNS),
                               (report.truth_error_rows, report.truth_error_table,
                                report.TRUTH_ERROR_COLUMNS)):
        built = frame(table)
        assert list(built.columns) == list(names)
        assert same([tuple(r) for r in built.itertuples(index=False, name=None)], rows(table))


def test_a_batch_row_is_the_same_from_the_columns_or_the_table(experiment_run):
    result, table = experiment_run
    from_columns = result_row(result)
    # the same run without its columns: the row is read from a DataFrame
    from_table = result_row(pipeline.RunResult(
        result.session, result.robot, result.config, result.variant, result.mapping,
        result.plan, result.simulation, result.similarity, table, result.summary))
    assert same(from_columns, from_table)
    assert from_columns["evaluated_frames"] == int(table["evaluated"].sum())
