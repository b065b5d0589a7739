"""Real-time settings of the loop thread: SCHED_FIFO, CPU affinity, mlockall, frozen GC.

:func:`apply_realtime` tries each requested setting, logs a warning naming what failed and
why (e.g. ``SCHED_FIFO priority 80: not permitted (needs CAP_SYS_NICE or an RLIMIT_RTPRIO
>= 80)``) and returns what was actually obtained, for meta.json; it never raises for a
setting the system refuses. Scheduling and affinity apply to the *calling thread* only
(Linux: pid 0 means the calling thread), so threads started before the call (the recorder's
writer) keep normal scheduling. :func:`restore` undoes the GC settings and the priority.

The timer slack of the thread is set to 1 ns (``prctl(PR_SET_TIMERSLACK)``) so that
``nanosleep`` is not rounded up by the default 50 us (SCHED_FIFO threads get 0 anyway).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import gc
import logging
import os
import sys
from dataclasses import asdict, dataclass, field

log = logging.getLogger(__name__)

__all__ = ["RealtimeRequest", "RealtimeResult", "apply_realtime", "restore"]

MCL_CURRENT = 1
MCL_FUTURE = 2
PR_SET_TIMERSLACK = 29

_libc = None


def _lib():
    global _libc
    if _libc is None:
        _libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    return _libc


@dataclass(frozen=True)
class RealtimeRequest:
    fifo_priority: int = 0  # 0 = keep normal scheduling
    cpus: tuple[int, ...] = ()
    lock_memory: bool = False
    freeze_gc: bool = True
    switch_interval_s: float | None = 1e-4  # GIL hand-over interval while running


@dataclass
class RealtimeResult:
    """What was obtained; ``errors`` lists one line per setting that failed."""

    scheduler: str = "SCHED_OTHER"
    fifo_priority: int = 0
    cpus: list[int] = field(default_factory=list)
    memory_locked: bool = False
    gc_frozen: bool = False
    timer_slack_ns: int | None = None
    switch_interval_s: float | None = None
    errors: list[str] = field(default_factory=list)
    _saved: dict = field(default_factory=dict, repr=False)

    def to_dict(self) -> dict:
        d = asdict(self)
        d.pop("_saved", None)
        return d


def _why(exc: OSError, need: str) -> str:
    if exc.errno in (errno.EPERM, errno.EACCES):
        return f"not permitted ({need})"
    return os.strerror(exc.errno or 0) or str(exc)


def apply_realtime(req: RealtimeRequest) -> RealtimeResult:
    res = RealtimeResult()
    try:
        res.cpus = sorted(os.sched_getaffinity(0))
    except OSError:  # pragma: no cover
        pass
    # timer slack
    try:
        if _lib().prctl(PR_SET_TIMERSLACK, 1, 0, 0, 0) == 0:
            res.timer_slack_ns = 1
    except (OSError, AttributeError):  # pragma: no cover - not Linux
        pass
    if req.cpus:
        try:
            os.sched_setaffinity(0, set(req.cpus))
            res.cpus = sorted(os.sched_getaffinity(0))
        except (OSError, ValueError) as exc:
            msg = (f"CPU affinity {list(req.cpus)}: "
                   + (_why(exc, "needs CAP_SYS_NICE") if isinstance(exc, OSError)
                      and exc.errno != errno.EINVAL else
                      f"not possible (CPUs available: {sorted(os.sched_getaffinity(0))})"))
            log.warning("%s; running on CPUs %s", msg, res.cpus)
            res.errors.append(msg)
    if req.lock_memory:
        rc = _lib().mlockall(MCL_CURRENT | MCL_FUTURE)
        if rc == 0:
            res.memory_locked = True
        else:
            e = ctypes.get_errno()
            why = ("not permitted (needs CAP_IPC_LOCK or a larger RLIMIT_MEMLOCK)"
                   if e in (errno.EPERM, errno.ENOMEM) else os.strerror(e))
            msg = f"mlockall(MCL_CURRENT|MCL_FUTURE): {why}"
            log.warning("%s; memory not locked", msg)
            res.errors.append(msg)
    if req.fifo_priority > 0:
        prio = int(req.fifo_priority)
        try:
            res._saved["sched"] = (os.sched_getscheduler(0), os.sched_getparam(0))
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
            res.scheduler = "SCHED_FIFO"
            res.fifo_priority = prio
        except OSError as exc:
            msg = (f"SCHED_FIFO priority {prio}: "
                   + _why(exc, f"needs CAP_SYS_NICE or an RLIMIT_RTPRIO >= {prio}"))
            log.warning("%s; normal scheduling", msg)
            res.errors.append(msg)
    if req.switch_interval_s is not None:
        res._saved["switch"] = sys.getswitchinterval()
        sys.setswitchinterval(req.switch_interval_s)
        res.switch_interval_s = req.switch_interval_s
    if req.freeze_gc:
        gc.collect()
        gc.freeze()
        res._saved["gc"] = gc.isenabled()
        gc.disable()
        res.gc_frozen = True
    return res


def restore(res: RealtimeResult) -> None:
    """Undo what :func:`apply_realtime` changed that matters after the loop (GC, priority,
    switch interval). Memory stays locked and affinity stays set (harmless at exit)."""
    saved = res._saved
    if "gc" in saved:
        gc.unfreeze()
        if saved.pop("gc"):
            gc.enable()
        res.gc_frozen = False
    if "switch" in saved:
        sys.setswitchinterval(saved.pop("switch"))
    if "sched" in saved:
        policy, param = saved.pop("sched")
        try:
            os.sched_setscheduler(0, policy, param)
        except OSError as exc:  # pragma: no cover
            log.warning("restoring the scheduling policy: %s", exc)


def set_thread_fifo(tid: int, priority: int, what: str) -> bool:
    """Put another thread (kernel id ``tid``) under SCHED_FIFO ``priority``; logs a warning
    naming ``what`` on failure. For a thread that shares the loop's GIL (bench/bench_loop.py's
    in-process ECU): below the loop, but above normal tasks, so it is never preempted by
    them while it holds the GIL the loop needs."""
    try:
        os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
        return True
    except OSError as exc:
        log.warning("%s: SCHED_FIFO priority %d: %s", what, priority,
                    _why(exc, "needs CAP_SYS_NICE"))
        return False
