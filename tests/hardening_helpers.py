"""Shared pieces of the hardening tests: running the CLI in-process, judging how it ended, and
small sessions to break."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pandas as pd
from typer.testing import CliRunner

from imitate_eval.cli import app

REPO = Path(__file__).resolve().parents[1]
WAVE = REPO / "datasets" / "synthetic" / "wave_short.parquet"
FIXTURES = Path(__file__).resolve().parent / "fixtures"
KINECTRON = FIXTURES / "kinectron_small.json"
KINECTREADER = FIXTURES / "kinectreader_small.csv"
NTU = FIXTURES / "ntu_two_bodies.skeleton"


def invoke(*args: object):
    """Run ``imitate-eval ARGS`` in this process; the result has exit_code and output."""
    return CliRunner().invoke(app, [str(a) for a in args])


def one_line_error(result, *fragments: str, code: int = 1) -> str:
    """Assert the command ended with exit ``code`` and one line ``imitate-eval: ...`` holding
    every fragment, no traceback and no internal error; return that line."""
    assert result.exit_code == code, result.output
    assert result.exception is None or isinstance(result.exception, SystemExit), \
        repr(result.exception)
    lines = result.output.strip().splitlines()
    assert len(lines) == 1, result.output
    line = lines[0]
    assert line.startswith("imitate-eval: "), line
    assert "internal error" not in line and "Traceback" not in result.output, line
    for fragment in fragments:
        assert fragment in line, f"{fragment!r} not in {line!r}"
    return line


def import_error(path: Path, **kwargs) -> str:
    """The one-line ImportFormatError of importing ``path`` (keyword arguments passed on); it
    starts with the file's name."""
    import pytest

    from imitate_eval.errors import ImportFormatError
    from imitate_eval.importers import import_recording

    with pytest.raises(ImportFormatError) as info:
        import_recording(path, **kwargs)
    message = str(info.value)
    assert "\n" not in message and message.startswith(str(path)), message
    return message


def short_table(n: int = 30) -> pd.DataFrame:
    """The first ``n`` frames of a shipped session as a wide-format table."""
    from imitate_eval.ingest import read_session, session_to_frame

    return session_to_frame(read_session(WAVE)).iloc[:n].reset_index(drop=True)


def dead_pid() -> int:
    """The pid of a process that has ended (and been reaped)."""
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    return child.pid


def is_root() -> bool:
    return hasattr(os, "geteuid") and os.geteuid() == 0
