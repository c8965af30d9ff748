"""Run every benchmark (``nox -s bench``), print the figures and save them as JSON.

Each ``bench_*.py`` module beside this file exposes ``run() -> dict`` of JSON-able numbers.
Speeds are reported as ratios measured in the same run (e.g. vectorised vs per-frame Python), so
they compare like with like on whatever machine runs them. Results go to reports/bench/bench.json.

Usage: python benchmarks/run.py [NAME ...] [--reference SRC]
(NAME: a ``bench_NAME.py`` beside this file, e.g. mapping, balance, batch; default all).
``--reference SRC``: the balance (and batch) benchmark also runs the package in SRC (e.g.
``git archive <commit> src | tar -x -C DIR``, then ``DIR/src``) in the same process, alternating
with this one, and reports the ratio.
"""

from __future__ import annotations

import importlib.util
import json
import os
import platform
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def load(name: str):
    spec = importlib.util.spec_from_file_location(f"bench_{name}", HERE / f"bench_{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # so that worker processes can unpickle its functions
    spec.loader.exec_module(module)
    return module


def main(argv: list[str]) -> int:
    if "--reference" in argv:
        at = argv.index("--reference")
        if at + 1 >= len(argv):
            print("--reference needs a folder", file=sys.stderr)
            return 2
        os.environ["IMITATE_EVAL_REFERENCE"] = argv[at + 1]
        argv = argv[:at] + argv[at + 2:]
    known = sorted(p.stem[len("bench_"):] for p in HERE.glob("bench_*.py"))
    if any(arg in ("-h", "--help") for arg in argv):
        print(f"usage: python benchmarks/run.py [NAME ...] [--reference SRC]; NAME one of "
              f"{', '.join(known)} (default all)")
        return 0
    unknown = [name for name in argv if name not in known]
    if unknown:
        print(f"unknown benchmark {unknown[0]!r}; expected one of {', '.join(known)}",
              file=sys.stderr)
        return 2
    names = argv or known
    results = {"machine": {"python": platform.python_version(), "processor": platform.machine(),
                           "system": platform.system()}}
    for name in names:
        started = time.perf_counter()
        print(f"== {name}", flush=True)
        figures = load(name).run()
        figures["bench_wall_s"] = round(time.perf_counter() - started, 2)
        results[name] = figures
        print(json.dumps(figures, indent=2), flush=True)
    out = HERE.parent / "reports" / "bench" / "bench.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    partial = out.with_name(out.name + ".tmp")     # never a half-written bench.json
    partial.write_text(json.dumps(results, indent=2) + "\n", encoding="utf-8")
    partial.replace(out)
    print(f"saved {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
