"""Benchmark plumbing: one row type and a median timer. Each ``bench_*.py`` module exposes
``rows(quick: bool) -> list[BenchRow]``; ``fusionloc.bench.run`` collects and prints them."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass


@dataclass(frozen=True)
class BenchRow:
    """One line of the benchmark table.

    ``ratio`` is oriented so that > 1 means ours is better (e.g. reference time / our time);
    ``target`` is the issue's threshold on ``ratio`` or on ``ours`` (see ``target_on``), if any.
    """

    name: str
    ours: float
    reference: float | None
    unit: str
    ratio: float | None
    target: str = ""
    passed: bool | None = None

    def as_json(self) -> dict[str, object]:
        return asdict(self)


def median_seconds(fn: Callable[[], object], repeats: int = 7, warmup: int = 1) -> float:
    """Median wall time of ``fn()`` over ``repeats`` runs after ``warmup`` runs."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    times.sort()
    return times[len(times) // 2]


def check(value: float | None, op: str, threshold: float) -> bool | None:
    """``value op threshold`` for op in ('>=', '<='); None when there is no value."""
    if value is None:
        return None
    return value >= threshold if op == ">=" else value <= threshold
