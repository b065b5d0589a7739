"""The reference ECU: an external CAN node that tracks a drive cycle (docs/ecu.md)."""

from bevhil.ecu.node import EcuError, EcuNode, EcuSummary, derate_factor
from bevhil.ecu.runlog import ECU_COLUMNS, EcuRunLog

__all__ = ["ECU_COLUMNS", "EcuError", "EcuNode", "EcuRunLog", "EcuSummary", "derate_factor"]
