"""The reference ECU's own record: ``ecu.csv`` (one row per 10 ms cycle) and
``ecu-summary.json``.

Rows come from the node's preallocated trace array (:data:`ECU_COLUMNS` order) and are
appended to the CSV in blocks (:meth:`EcuRecorder.write_rows`), so a run that is killed
keeps what was flushed. Units are in the column names; SOC is in percent, as on the bus.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

__all__ = ["ECU_COLUMNS", "ECU_COL", "EcuRecorder"]

#: Columns of ``ecu.csv`` and of :attr:`bevhil.ecu.node.EcuNode.trace`.
ECU_COLUMNS = (
    "t_s",                    # scenario time of the cycle (nominal deadline), s
    "desired_speed_m_s",      # drive-cycle set point
    "measured_speed_m_s",     # from MotorStatus.MotorSpeed (VehicleStatus before the first)
    "torque_pid_nm",          # speed PID output
    "torque_request_nm",      # sent TorqueRequest, after BatteryLimits derating
    "derate",                 # factor applied (1 = none)
    "enable",                 # Enable sent
    "alive_counter",          # AliveCounter sent
    "pack_voltage_v",         # BatteryStatus.PackVoltage (last received)
    "pack_current_a",         # BatteryStatus.PackCurrent, positive = discharge
    "soc_pct",                # BatteryStatus.SOC
    "max_discharge_a",        # BatteryLimits.MaxDischargeCurrent (NaN before the first)
    "max_charge_a",           # BatteryLimits.MaxChargeCurrent
    "motor_torque_nm",        # MotorStatus.MotorTorque
    "plant_state",            # PlantStatus.PlantState (-1 before the first)
    "plant_sim_time_s",       # PlantStatus.SimTime
    "echo",                   # MotorStatus.CommandCounterEcho (-1 before the first)
    "echo_latency_cycles",    # of the last echo seen: cycles from sending that counter (-1: none)
    "late_s",                 # how late the cycle woke after its deadline
)
ECU_COL = {name: i for i, name in enumerate(ECU_COLUMNS)}

_INT_COLS = frozenset(ECU_COL[n] for n in ("enable", "alive_counter", "plant_state", "echo",
                                           "echo_latency_cycles"))


class EcuRecorder:
    """Writes ``<dir>/ecu.csv`` and, at :meth:`close`, ``<dir>/ecu-summary.json``."""

    def __init__(self, run_dir: str | os.PathLike):
        self.dir = Path(run_dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.csv_path = self.dir / "ecu.csv"
        self.summary_path = self.dir / "ecu-summary.json"
        self._fh = open(self.csv_path, "w", newline="", buffering=1 << 16)
        self._fh.write(",".join(ECU_COLUMNS) + "\n")
        self.rows = 0

    def write_rows(self, block: np.ndarray) -> None:
        """Append rows (``n x len(ECU_COLUMNS)``) and flush them to the OS."""
        fh = self._fh
        for row in block.tolist():
            fh.write(",".join(
                (str(int(v)) if i in _INT_COLS and v == v else f"{v:.9g}")
                for i, v in enumerate(row)) + "\n")
        fh.flush()
        self.rows += len(block)

    def close(self, summary: dict | None = None) -> None:
        if not self._fh.closed:
            self._fh.close()
        if summary is not None:
            self.summary_path.write_text(json.dumps(summary, indent=2, sort_keys=True) + "\n")
