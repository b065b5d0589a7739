"""The sweep's results table: parameter columns then metric columns, one row per
configuration; CSV always, Parquet when pyarrow is importable; the Pareto front."""

from __future__ import annotations

import csv
import math
import os
from pathlib import Path

import numpy as np


class Results:
    """Columns by name (numpy arrays of equal length), in insertion order."""

    def __init__(self, columns: dict[str, np.ndarray]):
        self.columns = {k: np.asarray(v) for k, v in columns.items()}
        lens = {len(v) for v in self.columns.values()}
        if len(lens) > 1:
            raise ValueError(f"Results: expected columns of one length, but got {sorted(lens)}")

    def __len__(self) -> int:
        return len(next(iter(self.columns.values()))) if self.columns else 0

    def __getitem__(self, name: str) -> np.ndarray:
        return self.columns[name]

    @property
    def names(self) -> list[str]:
        return list(self.columns)

    def write_csv(self, path: str | os.PathLike) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        cols = [self.columns[k] for k in self.names]
        with open(path, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(self.names)
            for i in range(len(self)):
                w.writerow([_fmt(c[i]) for c in cols])
        return path

    def write_parquet(self, path: str | os.PathLike) -> Path | None:
        """Parquet via pyarrow; None (nothing written) when pyarrow is not installed."""
        try:
            import pyarrow as pa  # noqa: PLC0415
            import pyarrow.parquet as pq  # noqa: PLC0415
        except ImportError:
            return None
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table(dict(self.columns)), path)
        return path


def _fmt(v: float) -> str:
    if isinstance(v, (bool, np.bool_)):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    f = float(v)
    if math.isnan(f):
        return "nan"
    if math.isinf(f):
        return "inf" if f > 0 else "-inf"
    return f"{f:.10g}"


def pareto_front(cost: np.ndarray, benefit: np.ndarray) -> np.ndarray:
    """Mask of the non-dominated points: lower ``cost`` and higher ``benefit`` are better
    (e.g. acceleration time and range). Points with a non-finite value are never on it."""
    cost = np.asarray(cost, dtype=float)
    benefit = np.asarray(benefit, dtype=float)
    ok = np.isfinite(cost) & np.isfinite(benefit)
    mask = np.zeros(cost.shape, dtype=bool)
    idx = np.flatnonzero(ok)
    # sort by cost ascending, then benefit descending; a point is on the front when its
    # benefit beats every point before it
    order = idx[np.lexsort((-benefit[idx], cost[idx]))]
    best = -np.inf
    for i in order:
        if benefit[i] > best:
            mask[i] = True
            best = benefit[i]
    return mask
