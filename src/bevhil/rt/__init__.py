"""The real-time loop: the shell around the compiled cycle, the raw SocketCAN path, the
scheduler, real-time settings, the recorder and sd_notify (docs/hil-loop.md)."""

from bevhil._lazy import lazy_exports

_EXPORTS = {
    "HilLoop": "loop", "LoopResult": "loop", "machine_facts": "loop",
    "Recorder": "recorder", "RecorderError": "recorder",
    "RealtimeRequest": "realtime", "RealtimeResult": "realtime",
    "Scheduler": "schedule", "MonotonicClock": "clock", "ManualClock": "clock",
    "RawSocket": "rawio", "Notifier": "sdnotify", "read_timing": "timing",
    "TIMING_COLUMNS": "timing",
}
__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
