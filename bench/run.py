"""``make bench``: run every ``fusionloc.bench.bench_*`` module, print the table, write JSON."""

from __future__ import annotations

import argparse
import importlib
import json
import pkgutil
import sys
import traceback
from collections.abc import Sequence
from pathlib import Path

import fusionloc.bench as bench_pkg
from fusionloc.bench.common import BenchRow


def _fmt(value: float | None) -> str:
    if value is None:
        return "-"
    return f"{value:.4g}"


def collect(quick: bool, only: str | None) -> list[BenchRow]:
    rows: list[BenchRow] = []
    for info in sorted(pkgutil.iter_modules(bench_pkg.__path__), key=lambda m: m.name):
        if not info.name.startswith("bench_") or (only and only not in info.name):
            continue
        print(f"[bench] {info.name} ...", file=sys.stderr, flush=True)
        try:
            module = importlib.import_module(f"fusionloc.bench.{info.name}")
            rows.extend(module.rows(quick))
        except Exception:  # a failing benchmark module is reported, the others still run
            traceback.print_exc()
            rows.append(BenchRow(f"{info.name}-failed", float("nan"), None, "error", None, "", False))
    return rows


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="fusionloc-bench", description=__doc__)
    parser.add_argument("--json", type=Path, default=Path("bench-results.json"))
    parser.add_argument("--quick", action="store_true", help="fewer repetitions and smaller inputs")
    parser.add_argument("--only", help="run only modules whose name contains this")
    args = parser.parse_args(argv)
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
