"""Offline simulation: the stateful Plant above the kernels and the integrator, the
scenarios (drive cycles, terrain), the offline driver and its Trace (docs/model.md)."""

from bevhil._lazy import lazy_exports

_EXPORTS = {
    "Plant": "plant", "simulate": "offline", "Scenario": "scenarios",
    "get_scenario": "scenarios", "Trace": "offline", "TRACE_COLUMNS": "trace",
}
__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
