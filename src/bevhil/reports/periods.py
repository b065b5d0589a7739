"""Streaming per-message period, lateness and missed-frame statistics for CAN traffic.

:class:`PeriodAnalyzer` takes frames in chunks (numpy arrays of arbitration ids
and timestamps in seconds) and keeps, per key ``(arbitration id, extended, direction)``,
a fixed amount of state, so memory does not grow with the number of frames:

* count, first and last timestamp;
* period mean and population standard deviation (Welford's update), min, max;
* with a nominal period ``T``: the number of periods outside ``T +/- 10 %``
  (``|p - T| > 0.1 T``), gaps (``p > 2 T``: number, largest, and when it began);
* grid slots: the frames of a cyclic message ought to appear on an absolute grid
  ``t_a + k T``.  Every frame is given the slot it belongs to: the latest slot
  that begins no more than :data:`SLOT_TOLERANCE` ``T`` after the frame, and
  never a slot at or before the previous frame's.  Slots between two frames that
  got no frame are **missed** (counted, with the grid time of each run of them);
* lateness the way cyclictest reports it, against the frame's own slot:
  ``actual - slot time >= 0``.  The grid is anchored at the first frame and
  re-anchored at a frame that arrives early (``actual < slot time``, lateness 0
  for that frame) or that ends a silence longer than :data:`RESYNC_PERIODS`
  periods (the sender restarted with an unknown phase: its missed slots are the
  rounded silence, and that frame has no lateness sample).  Because the sender's
  clock is not the logger's, the grid also moves later, after every
  :data:`DRIFT_WINDOW` lateness samples, by the smallest lateness among them when
  that is above zero (a sender clock running fast is handled by the early
  re-anchoring).  Lateness is therefore delay above the least-delayed frames of
  recent windows; a rate error ``e`` between the clocks adds at most about
  ``2 * DRIFT_WINDOW * |e| * T``.  Min, mean and max are exact; percentiles
  come from a bounded histogram (see :data:`HIST_LINEAR_US`).

A lost frame is thus a miss, not lateness: the frame after it is measured
against its own slot.  A frame ``(1 - SLOT_TOLERANCE) T`` or more late cannot be
told from the next slot's frame and is taken for it (its own slot counts as
missed).

The nominal period comes from the caller (e.g. the DBC's ``GenMsgCycleTime``).
When it is unknown it is *estimated* as the median of the message's first
:data:`ESTIMATE_PERIODS` periods (or of all its periods, if it has fewer); the
nominal-dependent statistics of those first frames are computed once the
estimate exists, so every period counts.

Timestamps are shifted by an origin (the first timestamp seen unless given)
before any arithmetic, so absolute epoch timestamps keep their sub-microsecond
differences.

Histogram resolution: lateness is rounded to the nearest microsecond; values
below :data:`HIST_LINEAR_US` (1024 us) have 1 us bins, above that each octave
has :data:`HIST_SUB_BINS` (512) bins (relative resolution <= 1/512, about 0.2 %)
up to 2**27 us (134 s); beyond is one overflow bin.  A reported percentile is
the bin's midpoint clamped to the exact min and max.

Numerical kernels are ``bevhil._jit.njit`` functions on flat arrays with
named column indices; this module's Python layer only maps keys to slots.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from bevhil._jit import njit

log = logging.getLogger(__name__)

__all__ = [
    "PeriodAnalyzer",
    "ESTIMATE_PERIODS",
    "DRIFT_WINDOW",
    "HIST_LINEAR_US",
    "HIST_SUB_BINS",
    "OUTSIDE_FRACTION",
    "GAP_FACTOR",
    "SLOT_TOLERANCE",
    "RESYNC_PERIODS",
    "MISSED_RUNS",
    "PERCENTILES",
    "bin_width_us",
    "key_of",
]

#: Periods used to estimate an unknown nominal period (median of the first N).
ESTIMATE_PERIODS = 100
#: A period is "outside" when ``|p - T| > OUTSIDE_FRACTION * T``.
OUTSIDE_FRACTION = 0.1
#: A period is a gap when ``p > GAP_FACTOR * T``.
GAP_FACTOR = 2.0
#: A frame belongs to the latest grid slot beginning at most this fraction of ``T``
#: after it (so a frame up to ``(1 - SLOT_TOLERANCE) T`` late is late, not a miss).
SLOT_TOLERANCE = 0.1
#: A silence longer than this many periods re-anchors the grid (sender restarted).
RESYNC_PERIODS = 10
#: Runs of missed slots whose time is kept per message (the counts are complete).
MISSED_RUNS = 1000
#: Lateness samples per drift-tracking window (see :class:`PeriodAnalyzer`).
DRIFT_WINDOW = 16
#: Lateness below this many microseconds has 1 us histogram bins.
HIST_LINEAR_US = 1024
#: Bins per octave above :data:`HIST_LINEAR_US`.
HIST_SUB_BINS = 512
_HIST_OCTAVES = 17  # octaves 2**10 .. 2**27 us
_NBINS = HIST_LINEAR_US + _HIST_OCTAVES * HIST_SUB_BINS + 1  # last bin: overflow
#: Percentiles reported, and their result keys.
PERCENTILES = ((50.0, "p50"), (90.0, "p90"), (99.0, "p99"), (99.9, "p99_9"))

# Key layout (int64): bits 0-28 arbitration id, bit 29 extended, bit 30 transmitted.
_EXT_BIT = 1 << 29
_TX_BIT = 1 << 30
_ID_MASK = (1 << 29) - 1

# Float state columns.
F_FIRST, F_LAST, F_MEAN, F_M2, F_MIN, F_MAX = 0, 1, 2, 3, 4, 5
F_NOMINAL, F_NOM_LAST, F_ANCHOR, F_GAP_MAX, F_GAP_AT = 6, 7, 8, 9, 10
F_LAT_SUM, F_LAT_MIN, F_LAT_MAX, F_WMIN = 11, 12, 13, 14
_NF = 15
# Integer state columns. I_ANCHOR_K: the anchor frame's slot; I_SLOT: the last frame's.
I_COUNT, I_NPER, I_OUTSIDE, I_GAPS, I_ANCHOR_K, I_NOM_N = 0, 1, 2, 3, 4, 5
I_LAT_N, I_OOO, I_NBUF, I_ESTIMATING, I_WN = 6, 7, 8, 9, 10
I_SLOT, I_MISSED, I_RUNS, I_LONGEST, I_RESYNCS = 11, 12, 13, 14, 15
_NI = 16


def key_of(arbitration_id: int, extended: bool = False, tx: bool = False) -> int:
    """The int64 key :class:`PeriodAnalyzer` uses for one message stream."""
    return int(arbitration_id) | (_EXT_BIT if extended else 0) | (_TX_BIT if tx else 0)


# --------------------------------------------------------------------------- kernels


@njit
def _hist_bin(lat_us):
    """Histogram bin of a lateness in microseconds (>= 0)."""
    v = np.int64(lat_us + 0.5)
    if v < HIST_LINEAR_US:
        return v
    e = 0
    x = v
    while x >= HIST_LINEAR_US:
        x >>= 1
        e += 1
    b = HIST_LINEAR_US + (e - 1) * HIST_SUB_BINS + (x - HIST_SUB_BINS)
    if b >= _NBINS - 1:
        return _NBINS - 1
    return b


@njit
def _record_lateness(s, lat, fs, ist, hist):
    """Add one lateness sample ``lat`` (s) to slot ``s``."""
    ist[s, I_LAT_N] += 1
    fs[s, F_LAT_SUM] += lat
    if lat < fs[s, F_LAT_MIN]:
        fs[s, F_LAT_MIN] = lat
    if lat > fs[s, F_LAT_MAX]:
        fs[s, F_LAT_MAX] = lat
    hist[s, _hist_bin(lat * 1e6)] += 1


@njit
def _record_missed(s, at, m, ist, run_at, run_n):
    """``m`` consecutive grid slots without a frame, the first at time ``at`` (s)."""
    ist[s, I_MISSED] += m
    r = ist[s, I_RUNS]
    if r < run_at.shape[1]:
        run_at[s, r] = at
        run_n[s, r] = m
    ist[s, I_RUNS] = r + 1
    if m > ist[s, I_LONGEST]:
        ist[s, I_LONGEST] = m


@njit
def _reset_window(s, fs, ist):
    ist[s, I_WN] = 0
    fs[s, F_WMIN] = np.inf


@njit
def _nominal_step(s, t, fs, ist, hist, run_at, run_n, window):
    """Nominal-period statistics of slot ``s`` for a frame at ``t`` (s).

    Outside-10 %, gaps, the frame's grid slot (missed slots before it) and
    cyclictest-style lateness against that slot's time ``anchor + (k - k_a) T``.
    Needs ``fs[s, F_NOMINAL] > 0``.  Every ``window`` lateness samples (0: never)
    the grid moves later by the smallest lateness of those samples, so a sender
    clock slower than the logger's cannot make lateness grow without bound.
    """
    T = fs[s, F_NOMINAL]
    if ist[s, I_NOM_N] == 0:
        ist[s, I_NOM_N] = 1
        fs[s, F_NOM_LAST] = t
        fs[s, F_ANCHOR] = t
        ist[s, I_ANCHOR_K] = 0
        ist[s, I_SLOT] = 0
        _reset_window(s, fs, ist)
        return
    ist[s, I_NOM_N] += 1
    p = t - fs[s, F_NOM_LAST]
    fs[s, F_NOM_LAST] = t
    if abs(p - T) > OUTSIDE_FRACTION * T:
        ist[s, I_OUTSIDE] += 1
    if p > GAP_FACTOR * T:
        ist[s, I_GAPS] += 1
        if p > fs[s, F_GAP_MAX]:
            fs[s, F_GAP_MAX] = p
            fs[s, F_GAP_AT] = t - p
    last = ist[s, I_SLOT]
    ka = ist[s, I_ANCHOR_K]
    if p > RESYNC_PERIODS * T:
        # A long silence: the sender's phase after it is unknown. The slots in between
        # are the rounded silence; this frame anchors a new grid, without a sample.
        m = np.int64(np.floor(p / T + 0.5)) - 1
        if m > 0:
            _record_missed(s, fs[s, F_ANCHOR] + (last + 1 - ka) * T, m, ist, run_at, run_n)
        else:
            m = np.int64(0)
        k = last + 1 + m
        ist[s, I_RESYNCS] += 1
        fs[s, F_ANCHOR] = t
        ist[s, I_ANCHOR_K] = k
        ist[s, I_SLOT] = k
        _reset_window(s, fs, ist)
        return
    k = ka + np.int64(np.floor((t - fs[s, F_ANCHOR]) / T + SLOT_TOLERANCE))
    if k <= last:
        k = last + 1
    elif k > last + 1:
        _record_missed(s, fs[s, F_ANCHOR] + (last + 1 - ka) * T, k - last - 1, ist,
                       run_at, run_n)
    ist[s, I_SLOT] = k
    lat = t - (fs[s, F_ANCHOR] + (k - ka) * T)
    if lat < 0.0:
        fs[s, F_ANCHOR] = t
        ist[s, I_ANCHOR_K] = k
        lat = 0.0
    _record_lateness(s, lat, fs, ist, hist)
    if window > 0:
        if lat < fs[s, F_WMIN]:
            fs[s, F_WMIN] = lat
        ist[s, I_WN] += 1
        if ist[s, I_WN] >= window:
            if fs[s, F_WMIN] > 0.0:
                fs[s, F_ANCHOR] += fs[s, F_WMIN]
            _reset_window(s, fs, ist)


@njit
def _estimate_and_replay(s, fs, ist, hist, buf, run_at, run_n, window):
    """Fix slot ``s``'s nominal period as the median buffered period, then replay."""
    n = ist[s, I_NBUF]
    ist[s, I_ESTIMATING] = 0
    ist[s, I_NBUF] = 0
    if n < 2:
        return
    med = np.median(buf[s, 1:n] - buf[s, 0 : n - 1])
    if not med > 0.0:
        return  # all periods zero: no usable nominal period
    fs[s, F_NOMINAL] = med
    for i in range(n):
        _nominal_step(s, buf[s, i], fs, ist, hist, run_at, run_n, window)


@njit
def _add_frames(slots, ts, fs, ist, hist, buf, run_at, run_n, window):
    """Feed frames (slot index, timestamp in s since origin) in arrival order."""
    nbuf_max = buf.shape[1]
    for i in range(slots.shape[0]):
        s = slots[i]
        t = ts[i]
        c = ist[s, I_COUNT]
        if c == 0:
            ist[s, I_COUNT] = 1
            fs[s, F_FIRST] = t
            fs[s, F_LAST] = t
        else:
            p = t - fs[s, F_LAST]
            if p < 0.0:
                ist[s, I_OOO] += 1
                continue
            ist[s, I_COUNT] = c + 1
            fs[s, F_LAST] = t
            n = ist[s, I_NPER] + 1
            ist[s, I_NPER] = n
            d = p - fs[s, F_MEAN]
            fs[s, F_MEAN] += d / n
            fs[s, F_M2] += d * (p - fs[s, F_MEAN])
            if n == 1 or p < fs[s, F_MIN]:
                fs[s, F_MIN] = p
            if n == 1 or p > fs[s, F_MAX]:
                fs[s, F_MAX] = p
        if fs[s, F_NOMINAL] > 0.0:
            _nominal_step(s, t, fs, ist, hist, run_at, run_n, window)
        elif ist[s, I_ESTIMATING] == 1:
            k = ist[s, I_NBUF]
            buf[s, k] = t
            ist[s, I_NBUF] = k + 1
            if k + 1 == nbuf_max:
                _estimate_and_replay(s, fs, ist, hist, buf, run_at, run_n, window)


@njit
def _finish_estimates(fs, ist, hist, buf, run_at, run_n, window):
    for j in range(fs.shape[0]):
        if ist[j, I_ESTIMATING] == 1:
            _estimate_and_replay(j, fs, ist, hist, buf, run_at, run_n, window)


# --------------------------------------------------------------------------- Python API


def _bin_value_us(b: int) -> float:
    """Midpoint (us) of the integer-microsecond values histogram bin ``b`` holds."""
    if b < HIST_LINEAR_US:
        return float(b)
    j = b - HIST_LINEAR_US
    e = j // HIST_SUB_BINS + 1
    x = j % HIST_SUB_BINS + HIST_SUB_BINS
    return float((x << e) + ((1 << e) - 1) / 2.0)


def _bin_low_us(b: int) -> int:
    """Smallest whole-microsecond value histogram bin ``b`` holds."""
    if b < HIST_LINEAR_US:
        return b
    j = b - HIST_LINEAR_US
    e = j // HIST_SUB_BINS + 1
    return (j % HIST_SUB_BINS + HIST_SUB_BINS) << e


def bin_width_us(low_us: int) -> int:
    """Width (us) of the lateness histogram bin that starts at ``low_us``: 1 below
    :data:`HIST_LINEAR_US`, then doubling every octave (2 us from 1024 us, 4 us from 2048 us)."""
    low_us = int(low_us)
    if low_us < HIST_LINEAR_US:
        return 1
    return 1 << (low_us.bit_length() - HIST_LINEAR_US.bit_length() + 1)


class PeriodAnalyzer:
    """Streaming per-message period statistics (bounded memory: O(number of ids)).

    :param nominal_periods: nominal period in seconds per arbitration id (an int
        key applies to standard and extended frames with that number; a key
        ``(id, is_extended)`` applies to one of them and wins).  Values ``<= 0``
        or ``None`` count as unknown; unknown periods are estimated.
    :param origin: timestamp subtracted from every timestamp before arithmetic;
        default: the first timestamp given.
    :param drift_window: lateness samples after which the lateness grid moves
        later by their smallest lateness (clock-drift tracking); 0 turns it off.
    :param missed_runs: runs of missed slots whose times are kept per message
        (the counts are always complete).

    Feed frames with :meth:`add_chunk` in capture order, then call :meth:`result`.
    """

    def __init__(
        self,
        nominal_periods: (Mapping[int, float | None] | Mapping[tuple[int, bool], float | None]
                         | None) = None,
        origin: float | None = None,
        drift_window: int = DRIFT_WINDOW,
        missed_runs: int = MISSED_RUNS,
    ) -> None:
        self._nom_any: dict[int, float] = {}
        self._nom_exact: dict[tuple[int, bool], float] = {}
        for k, v in (nominal_periods or {}).items():
            if v is None or not v > 0 or not math.isfinite(v):
                continue
            if isinstance(k, tuple):
                self._nom_exact[(int(k[0]), bool(k[1]))] = float(v)
            else:
                self._nom_any[int(k)] = float(v)
        self.origin = origin
        self.drift_window = int(drift_window)
        self._slot_of: dict[int, int] = {}
        self._keys: list[int] = []
        self._nominal_source: list[str | None] = []
        cap = 16
        self._fs = np.zeros((cap, _NF))
        self._ist = np.zeros((cap, _NI), dtype=np.int64)
        self._hist = np.zeros((cap, _NBINS), dtype=np.int32)
        self._buf = np.zeros((cap, ESTIMATE_PERIODS + 1))
        self._run_at = np.zeros((cap, max(0, int(missed_runs))))
        self._run_n = np.zeros((cap, max(0, int(missed_runs))), dtype=np.int64)

    # -- slots

    def _nominal_for(self, key: int) -> float | None:
        arb = key & _ID_MASK
        ext = bool(key & _EXT_BIT)
        nominal = self._nom_exact.get((arb, ext))
        if nominal is None:
            nominal = self._nom_any.get(arb)
        return nominal

    def _grow(self, need: int) -> None:
        cap = self._fs.shape[0]
        if need <= cap:
            return
        new = max(need, 2 * cap)

        def grown(a: np.ndarray) -> np.ndarray:
            out = np.zeros((new,) + a.shape[1:], dtype=a.dtype)
            out[: a.shape[0]] = a
            return out

        self._fs, self._ist = grown(self._fs), grown(self._ist)
        self._hist, self._buf = grown(self._hist), grown(self._buf)
        self._run_at, self._run_n = grown(self._run_at), grown(self._run_n)

    def _new_slot(self, key: int) -> int:
        s = len(self._keys)
        self._grow(s + 1)
        self._slot_of[key] = s
        self._keys.append(key)
        nominal = self._nominal_for(key)
        self._fs[s, F_LAT_MIN] = np.inf
        self._fs[s, F_LAT_MAX] = -np.inf
        if nominal is None:
            self._ist[s, I_ESTIMATING] = 1
            self._nominal_source.append("estimated")
        else:
            self._fs[s, F_NOMINAL] = nominal
            self._nominal_source.append("dbc")
        return s

    # -- feeding

    def add_chunk(
        self,
        ids: np.ndarray,
        timestamps: np.ndarray,
        extended: np.ndarray | None = None,
        tx: np.ndarray | None = None,
    ) -> None:
        """Add frames in capture order.

        :param ids: arbitration ids (integers, 29 bits at most).
        :param timestamps: seconds (float64), same length.
        :param extended: bool per frame: extended (29-bit) id; default: ``ids > 0x7FF``.
        :param tx: bool per frame: transmitted by the logging node; default: all received.
        """
        ids = np.asarray(ids, dtype=np.int64)
        ts = np.asarray(timestamps, dtype=np.float64)
        if ids.shape != ts.shape or ids.ndim != 1:
            raise ValueError(
                f"add_chunk: expected 1-d ids and timestamps of one length, "
                f"but got shapes {ids.shape} and {ts.shape}"
            )
        if ids.size == 0:
            return
        keys = ids & _ID_MASK
        if extended is None:
            keys = keys | np.where(ids > 0x7FF, _EXT_BIT, 0)
        else:
            keys = keys | np.where(np.asarray(extended, dtype=bool), _EXT_BIT, 0)
        if tx is not None:
            keys = keys | np.where(np.asarray(tx, dtype=bool), _TX_BIT, 0)
        if self.origin is None:
            self.origin = float(ts[0])
        rel = ts - self.origin
        uniq, inv = np.unique(keys, return_inverse=True)
        slot_of = self._slot_of
        slot_ids = np.fromiter(
            (slot_of[k] if k in slot_of else self._new_slot(k) for k in uniq.tolist()),
            dtype=np.int64,
            count=uniq.size,
        )
        slots = slot_ids[inv.reshape(-1)]
        _add_frames(slots, rel, self._fs, self._ist, self._hist, self._buf, self._run_at,
                    self._run_n, self.drift_window)

    # -- results

    def __len__(self) -> int:
        return len(self._keys)

    def result(self) -> list[dict]:
        """Statistics per message stream, sorted by (id, extended, direction).

        Does not change the analyzer: unknown nominal periods still being
        estimated are finished on a copy.  Each dict has the keys ``id``,
        ``extended``, ``direction`` ('rx'/'tx'), ``count``, ``first_s``,
        ``last_s`` (since :attr:`origin`), ``nominal_period_s``,
        ``nominal_source`` ('dbc', 'estimated' or None), ``period`` (``mean_s``,
        ``std_s``, ``min_s``, ``max_s``), ``outside_10pct``, ``gaps``
        (``count``, ``max_s``, ``at_s``), ``missed`` (``count``, ``fraction``,
        ``run_count``, ``longest_run``, ``resyncs``, ``runs``: a list of
        ``{"at_s", "slots"}``, the grid time of a run's first missed slot and its
        length), ``lateness_us`` (``count``, ``min``, ``avg``, ``max``, ``p50``,
        ``p90``, ``p99``, ``p99_9``, ``histogram``: ``{"us": [bin's lowest value],
        "count": [...]}`` over the non-empty bins) and ``out_of_order`` (frames
        older than the one before, skipped).  Fields that need two frames, or a
        nominal period, are None without them.
        """
        n = len(self._keys)
        fs, ist, hist = self._fs[:n], self._ist[:n], self._hist[:n]
        run_at, run_n = self._run_at[:n], self._run_n[:n]
        pending = np.flatnonzero(ist[:, I_ESTIMATING] == 1)
        if pending.size:
            fs, ist, hist = fs.copy(), ist.copy(), hist.copy()
            run_at, run_n = run_at.copy(), run_n.copy()
            sub_f, sub_i = fs[pending].copy(), ist[pending].copy()
            sub_h, sub_b = hist[pending].copy(), self._buf[pending].copy()
            sub_ra, sub_rn = run_at[pending].copy(), run_n[pending].copy()
            _finish_estimates(sub_f, sub_i, sub_h, sub_b, sub_ra, sub_rn, self.drift_window)
            fs[pending], ist[pending], hist[pending] = sub_f, sub_i, sub_h
            run_at[pending], run_n[pending] = sub_ra, sub_rn
        out = [self._row(s, fs[s], ist[s], hist[s], run_at[s], run_n[s]) for s in range(n)]
        out.sort(key=lambda r: (r["id"], r["extended"], r["direction"]))
        return out

    def _row(self, s: int, f: np.ndarray, i: np.ndarray, h: np.ndarray, run_at: np.ndarray,
             run_n: np.ndarray) -> dict:
        key = self._keys[s]
        count = int(i[I_COUNT])
        nominal = float(f[F_NOMINAL]) if f[F_NOMINAL] > 0 else None
        source = self._nominal_source[s] if nominal is not None else None
        row: dict = {
            "id": key & _ID_MASK,
            "extended": bool(key & _EXT_BIT),
            "direction": "tx" if key & _TX_BIT else "rx",
            "count": count,
            "first_s": float(f[F_FIRST]),
            "last_s": float(f[F_LAST]),
            "nominal_period_s": nominal,
            "nominal_source": source,
            "period": None,
            "outside_10pct": None,
            "gaps": None,
            "missed": None,
            "lateness_us": None,
            "out_of_order": int(i[I_OOO]),
        }
        nper = int(i[I_NPER])
        if nper == 0:
            return row
        row["period"] = {
            "mean_s": float(f[F_MEAN]),
            "std_s": math.sqrt(max(float(f[F_M2]), 0.0) / nper),
            "min_s": float(f[F_MIN]),
            "max_s": float(f[F_MAX]),
        }
        if nominal is None:
            return row
        row["outside_10pct"] = int(i[I_OUTSIDE])
        gaps = int(i[I_GAPS])
        row["gaps"] = {
            "count": gaps,
            "max_s": float(f[F_GAP_MAX]) if gaps else None,
            "at_s": float(f[F_GAP_AT]) if gaps else None,
        }
        missed = int(i[I_MISSED])
        nruns = int(i[I_RUNS])
        kept = min(nruns, run_at.shape[0])
        row["missed"] = {
            "count": missed,
            "fraction": missed / (missed + int(i[I_NOM_N])),
            "run_count": nruns,
            "longest_run": int(i[I_LONGEST]),
            "resyncs": int(i[I_RESYNCS]),
            "runs": [{"at_s": float(run_at[j]), "slots": int(run_n[j])} for j in range(kept)],
        }
        nlat = int(i[I_LAT_N])
        if nlat:
            lo, hi = float(f[F_LAT_MIN]) * 1e6, float(f[F_LAT_MAX]) * 1e6
            lat: dict[str, Any] = {
                "count": nlat,
                "min": lo,
                "avg": float(f[F_LAT_SUM]) / nlat * 1e6,
                "max": hi,
            }
            cum = np.cumsum(h, dtype=np.int64)
            for pct, name in PERCENTILES:
                rank = max(1, math.ceil(pct / 100.0 * nlat - 1e-9))
                b = int(np.searchsorted(cum, rank))
                v = hi if b >= _NBINS - 1 else _bin_value_us(b)
                lat[name] = min(max(v, lo), hi)
            nz = np.flatnonzero(h)
            lat["histogram"] = {"us": [_bin_low_us(int(b)) for b in nz],
                                "count": [int(h[b]) for b in nz]}
            row["lateness_us"] = lat
        return row
