"""The reference ECU: an external CAN node that tracks a drive cycle (docs/ecu.md)."""

from bevhil.ecu.node import EcuError, EcuNode, EcuSummary, derate_factor
from bevhil.ecu.recorder import ECU_COLUMNS, EcuRecorder

__all__ = ["ECU_COLUMNS", "EcuError", "EcuNode", "EcuRecorder", "EcuSummary", "derate_factor"]
