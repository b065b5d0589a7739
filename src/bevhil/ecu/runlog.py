"""The reference ECU's own record: ``ecu.csv`` (one row per 10 ms cycle) and
``ecu-summary.json``.

Rows come from the node's preallocated trace array (:data:`ECU_COLUMNS` order) and are
appended to the CSV in blocks (:meth:`EcuRunLog.write_rows`), so a run that is killed
keeps what was flushed. Units are in the column names (SI; SOC in percent); the plant's
values are the mapping's outputs as last received (the bevhil DBC message that carries
each on bevhil's own mapping in the comments), NaN or -1 while none was, or when the
mapping does not carry them.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TextIO

import numpy as np

from bevhil.rundir import RunDirError, write_json_atomic

__all__ = ["ECU_COLUMNS", "ECU_COL", "EcuRunLog"]

#: Columns of ``ecu.csv`` and of :attr:`bevhil.ecu.node.EcuNode.trace`.
ECU_COLUMNS = (
    "t_s",                    # scenario time of the cycle (nominal deadline), s
    "desired_speed_m_s",      # drive-cycle set point
    "measured_speed_m_s",     # motor_speed x radius / gear (vehicle_speed before the first)
    "torque_pid_nm",          # speed PID output
    "torque_request_nm",      # sent torque_request, after the battery-limit derating
    "derate",                 # factor applied (1 = none)
    "enable",                 # enable sent
    "alive_counter",          # command counter sent (NaN: the command has none)
    "pack_voltage_v",         # pack_voltage (BatteryStatus.PackVoltage)
    "pack_current_a",         # pack_current, positive = discharge (BatteryStatus)
    "soc_pct",                # 100 x soc (BatteryStatus.SOC)
    "max_discharge_a",        # max_discharge_current (BatteryLimits)
    "max_charge_a",           # max_charge_current (BatteryLimits)
    "motor_torque_nm",        # motor_torque (MotorStatus)
    "plant_state",            # plant_state 0..4 = Init..Fault (PlantStatus; -1: none yet)
    "plant_sim_time_s",       # sim_time (PlantStatus.SimTime)
    "echo",                   # command_counter_echo (MotorStatus; -1: none yet)
    "echo_latency_cycles",    # of the last echo seen: cycles from sending that counter (-1: none)
    "late_s",                 # how late the cycle woke after its deadline
)
ECU_COL = {name: i for i, name in enumerate(ECU_COLUMNS)}

_INT_COLS = frozenset(ECU_COL[n] for n in ("enable", "alive_counter", "plant_state", "echo",
                                           "echo_latency_cycles"))


class EcuRunLog:
    """Writes ``<dir>/ecu.csv`` and, at :meth:`close`, ``<dir>/ecu-summary.json``.

    Through :mod:`bevhil.rundir`: an earlier ECU record is never overwritten (a folder that
    holds one is refused at once, one line); the folder and ``ecu.csv`` (``O_EXCL``) are
    made with the first rows, so an ECU started next to a plant that is still starting
    never makes the plant's new run folder non-empty; the CSV is fsynced at close and the
    summary written atomically (temporary file, fsync, rename).
    """

    FILES = ("ecu.csv", "ecu-summary.json")

    def __init__(self, run_dir: str | os.PathLike):
        self.dir = Path(run_dir)
        self.csv_path = self.dir / "ecu.csv"
        self.summary_path = self.dir / "ecu-summary.json"
        if self.dir.exists() and not self.dir.is_dir():
            raise RunDirError(f"ECU record {self.dir}: expected a folder, but got a file")
        there = [n for n in self.FILES if (self.dir / n).exists()]
        if there:
            raise RunDirError(f"ECU record {self.dir}: expected a folder without an earlier "
                              f"ECU record, but got one holding {', '.join(there)} (records "
                              f"are never overwritten)")
        self._fh: TextIO | None = None
        self.rows = 0

    def _open(self):
        if self._fh is None:
            self.dir.mkdir(parents=True, exist_ok=True)
            self._fh = open(self.csv_path, "x", newline="", buffering=1 << 16)
            self._fh.write(",".join(ECU_COLUMNS) + "\n")
        return self._fh

    def write_rows(self, block: np.ndarray) -> None:
        """Append rows (``n x len(ECU_COLUMNS)``) and flush them to the OS."""
        fh = self._open()
        for row in block.tolist():
            fh.write(",".join(
                (str(int(v)) if i in _INT_COLS and v == v else f"{v:.9g}")
                for i, v in enumerate(row)) + "\n")
        fh.flush()
        self.rows += len(block)

    def close(self, summary: dict | None = None) -> None:
        fh = self._open()
        if not fh.closed:
            fh.flush()
            os.fsync(fh.fileno())
            fh.close()
        if summary is not None:
            write_json_atomic(self.summary_path, summary)
