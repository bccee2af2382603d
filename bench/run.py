"""``make bench``: run every ``fusionloc.bench.bench_*`` module, print the table, write JSON.

Each module runs in a fresh interpreter, so that the library state one leaves behind (Open3D
thread limits, allocator and thread pools) cannot change another's figures."""

from __future__ import annotations

import argparse
import importlib
import json
import pkgutil
import subprocess
import sys
import tempfile
import traceback
from collections.abc import Sequence
from pathlib import Path

import fusionloc.bench as bench_pkg
from fusionloc.bench.common import BenchRow


def _fmt(value: float | None) -> str:
    if value is None:
        return "-"
    return f"{value:.4g}"


def _modules(only: str | None) -> list[str]:
    return [info.name for info in sorted(pkgutil.iter_modules(bench_pkg.__path__), key=lambda m: m.name)
            if info.name.startswith("bench_") and not (only and only not in info.name)]


def _run_module(name: str, quick: bool) -> list[BenchRow]:
    """The rows of one module, in this interpreter; a failing module gives one failed row."""
    try:
        module = importlib.import_module(f"fusionloc.bench.{name}")
        return list(module.rows(quick))
    except Exception:  # a failing benchmark module is reported, the others still run
        traceback.print_exc()
        return [BenchRow(f"{name}-failed", float("nan"), None, "error", None, "", False)]


def collect(quick: bool, only: str | None) -> list[BenchRow]:
    rows: list[BenchRow] = []
    for name in _modules(only):
        print(f"[bench] {name} ...", file=sys.stderr, flush=True)
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "rows.json"
            argv = [sys.executable, "-m", "fusionloc.bench.run", "--module", name, "--json", str(out)]
            done = subprocess.run(argv + (["--quick"] if quick else []), check=False)
            if done.returncode != 0 or not out.is_file():
                rows.append(BenchRow(f"{name}-failed", float("nan"), None, "error", None, "", False))
                continue
            rows.extend(BenchRow(**row) for row in json.loads(out.read_text(encoding="utf-8")))
    return rows


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="fusionloc-bench", description=__doc__)
    parser.add_argument("--json", type=Path, default=Path("bench-results.json"))
    parser.add_argument("--quick", action="store_true", help="fewer repetitions and smaller inputs")
    parser.add_argument("--only", help="run only modules whose name contains this")
    parser.add_argument("--module", help=argparse.SUPPRESS)  # one module, in this interpreter
    args = parser.parse_args(argv)
    if args.module:
        rows = _run_module(args.module, args.quick)
        args.json.write_text(json.dumps([r.as_json() for r in rows]) + "\n", encoding="utf-8")
        return 0
    rows = collect(args.quick, args.only)
    header = f"{'name':34} | {'ours':>11} | {'reference':>11} | {'unit':14} | {'ratio':>8} | target       | ok"
    print(header)
    print("-" * len(header))
    for r in rows:
        ok = "-" if r.passed is None else ("yes" if r.passed else "NO")
        print(f"{r.name:34} | {_fmt(r.ours):>11} | {_fmt(r.reference):>11} | {r.unit:14} | "
              f"{_fmt(r.ratio):>8} | {r.target:12} | {ok}")
    payload = [r.as_json() for r in rows]
    args.json.write_text(json.dumps(payload, indent=2) + "\n", encoding="utf-8")
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
