"""Reports: the jitter analysis of any CAN capture, the run report of a run folder (JSON,
PNG, HTML), the paper-style figures (docs/jitter.md)."""

from bevhil._lazy import lazy_exports

_EXPORTS = {
    "analyze_capture": "capture", "format_table": "capture", "CaptureError": "capture",
    "build_report": "runreport", "write_report": "runreport", "ReportError": "runreport",
}
__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
