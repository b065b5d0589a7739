"""Running a sweep: chunks of configurations, each one batched kernel call, in process.

A chunk is ``chunk_size`` consecutive points of the spec; :func:`evaluate_chunk` builds and
validates its configurations, runs every experiment in one batched call and returns its
columns. The same function is the Dask task (:mod:`bevhil.sweep.dask_runner`).
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Iterable
from typing import Any, TextIO

import numpy as np

from bevhil.sweep.metrics import derive, prepare_batch, run_kernels
from bevhil.sweep.results import Results
from bevhil.sweep.spec import Spec


def chunks(n: int, size: int) -> list[tuple[int, int]]:
    return [(lo, min(n, lo + size)) for lo in range(0, n, size)]


def evaluate_chunk(spec: Spec, start: int, points: list[dict[str, Any]],
                   parallel: bool = True) -> tuple[int, dict[str, np.ndarray]]:
    """Metric columns for ``points`` (configurations ``start``...)."""
    opt = spec.options()
    cfgs = spec.configs(points, start)
    b = prepare_batch(cfgs, opt)
    return start, derive(b, run_kernels(b, parallel, opt.kernel), opt)


def assemble(spec: Spec, points: list[dict[str, Any]],
             parts: Iterable[tuple[int, dict[str, np.ndarray]]]) -> Results:
    """Parameter columns then metric columns, rows in spec order."""
    cols: dict[str, np.ndarray] = {"config": np.arange(len(points))}
    for p in spec.parameters:
        cols[p.name] = np.array([pt[p.name] for pt in points])
    parts = sorted(parts, key=lambda kv: kv[0])
    for name in parts[0][1]:
        cols[name] = np.concatenate([c[name] for _, c in parts])
    return Results(cols)


class Progress:
    """Progress on ``stream``: a bar redrawn in place on a TTY, else a plain line at most
    every ``every_s`` seconds (and at the end)."""

    def __init__(self, total: int, stream: TextIO | None = None, tty: bool | None = None, every_s: float = 5.0,
                 clock: Callable[[], float] = time.monotonic, label: str = "sweep"):
        self.total = total
        self.stream = stream if stream is not None else sys.stderr
        self.tty = self.stream.isatty() if tty is None else tty
        self.every_s = every_s
        self.clock = clock
        self.label = label
        self.t0 = clock()
        self.last = -1e18
        self.done = 0

    def _rate(self) -> float:
        dt = self.clock() - self.t0
        return self.done / dt if dt > 0 else 0.0

    def update(self, n: int) -> None:
        self.done += n
        now = self.clock()
        if self.tty:
            width = 30
            fill = int(width * self.done / max(self.total, 1))
            self.stream.write(f"\r{self.label} [{'#' * fill}{'.' * (width - fill)}] "
                              f"{self.done}/{self.total} {self._rate():.0f}/s")
            if self.done >= self.total:
                self.stream.write("\n")
            self.stream.flush()
        elif now - self.last >= self.every_s or self.done >= self.total:
            self.last = now
            pct = 100.0 * self.done / max(self.total, 1)
            self.stream.write(f"{self.label}: {self.done}/{self.total} configurations "
                              f"({pct:.0f}%), {self._rate():.0f}/s\n")
            self.stream.flush()


def run_local(spec: Spec, progress: Progress | None = None, parallel: bool = True) -> Results:
    """The whole sweep in this process, chunk by chunk (prange inside each chunk)."""
    points = spec.points()
    parts = []
    for lo, hi in chunks(len(points), spec.sweep.chunk_size):
        parts.append(evaluate_chunk(spec, lo, points[lo:hi], parallel))
        if progress is not None:
            progress.update(hi - lo)
    return assemble(spec, points, parts)
