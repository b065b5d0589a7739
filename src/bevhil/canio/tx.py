"""Status messages: what each carries, and when it is sent (phase-locked to the loop).

Schedule. The plant's cyclic status messages (the ``tx`` messages of
:data:`bevhil.canio.dbc.SIGNAL_MAP` that have a ``GenMsgCycleTime``) are ordered by frame
id; message ``i`` with cycle time ``C`` ms is sent on the loop cycles ``k`` (deadline
indices) with ``k % every == phase``, where ``every = C / period`` (must be a whole
number: a loop rate that does not divide a cycle time is a :class:`ConfigError`) and
``phase = i % every``. So at 1 kHz: MotorStatus (0x200, 10 ms) on k = 0, 10, 20, ...;
BatteryStatus (0x210) k = 1, 11, ...; VehicleStatus (0x220, 20 ms) k = 2, 22, ...;
BatteryLimits (0x300, 100 ms) k = 3, 103, ...; PlantStatus (0x310) k = 4, 104, ...
The per-slot tuples are built once for the hyperperiod (lcm of the ``every``); the hot path
is one tuple lookup ``slots[k % hyper]``.

Values (SI plant outputs -> DBC units), see :func:`plant_providers`:

* MotorStatus: MotorSpeed = omega * 60/(2 pi) rpm, MotorTorque = k*I N*m, MotorCurrent A,
  MotorVoltage V, CommandCounterEcho = AliveCounter of the last accepted command;
* BatteryStatus: PackVoltage V, PackCurrent A (positive = discharge), SOC = 100 * soc %;
* VehicleStatus: VehicleSpeed = 3.6 * v km/h, Grade = 100 * tan(grade) %, Odometer m
  (distance travelled, the sum of |delta position| since start or reset);
* BatteryLimits: MaxDischargeCurrent / MaxChargeCurrent = the pack currents available now
  (``Y_IDIS_LIM`` / ``Y_ICHG_LIM``), A;
* PlantStatus: from the loop (state, fault bits, LatenessMax us, SimTime s).
"""

from __future__ import annotations

import math
from collections.abc import Callable

from bevhil.canio.dbc import SIGNAL_MAP
from bevhil.errors import ConfigError
from bevhil.plant import indices as ix
from bevhil.units import RPM_PER_RAD_S

__all__ = ["TX_SIGNALS", "TxStatus", "TxScheduler", "plant_providers", "tx_schedule"]


#: Signal order of each status message's encoder (= the order providers return values in).
TX_SIGNALS: dict[str, tuple[str, ...]] = {
    "MotorStatus": ("MotorSpeed", "MotorTorque", "MotorCurrent", "MotorVoltage",
                    "CommandCounterEcho"),
    "BatteryStatus": ("PackVoltage", "PackCurrent", "SOC"),
    "VehicleStatus": ("VehicleSpeed", "Grade", "Odometer"),
    "BatteryLimits": ("MaxDischargeCurrent", "MaxChargeCurrent"),
    "PlantStatus": ("PlantState", "CommandTimeout", "ChecksumError", "CounterError",
                    "OutOfRange", "Overrun", "BatteryLimit", "LatenessMax", "SimTime"),
}


class TxStatus:
    """Loop-side values the status messages need beyond the plant arrays."""

    __slots__ = ("echo", "odometer_m")

    def __init__(self) -> None:
        self.echo = 0
        self.odometer_m = 0.0


def plant_providers(y, x, status: TxStatus) -> dict[str, Callable[[], list]]:
    """Value providers for the four physics messages, reading ``y``/``x`` in place."""
    def motor():
        return [y[ix.Y_OMEGA] * RPM_PER_RAD_S, y[ix.Y_TORQUE], y[ix.Y_MOTOR_I],
                y[ix.Y_MOTOR_V], status.echo]

    def battery():
        return [y[ix.Y_PACK_V], y[ix.Y_PACK_I], x[ix.X_SOC] * 100.0]

    def vehicle():
        return [y[ix.Y_SPEED] * 3.6, math.tan(y[ix.Y_GRADE]) * 100.0, status.odometer_m]

    def limits():
        return [y[ix.Y_IDIS_LIM], y[ix.Y_ICHG_LIM]]

    return {"MotorStatus": motor, "BatteryStatus": battery, "VehicleStatus": vehicle,
            "BatteryLimits": limits}


def tx_schedule(codec, period_s: float) -> list[tuple[str, int, int, int]]:
    """``[(name, frame_id, every, phase)]`` of the cyclic status messages, by frame id."""
    cycles = codec.cycle_times_ms
    msgs = []
    for name, spec in SIGNAL_MAP.items():
        if spec.direction == "tx" and spec.cyclic and name in cycles:
            msgs.append((codec.encoder(name, TX_SIGNALS[name]).frame_id, name))
    out = []
    for i, (fid, name) in enumerate(sorted(msgs)):
        c_s = cycles[name] / 1000.0
        ratio = c_s / period_s
        every = round(ratio)
        if every < 1 or abs(ratio - every) > 1e-6 * max(1.0, ratio):
            raise ConfigError(f"loop.rate_hz: expected a rate at which every DBC cycle time "
                              f"is a whole number of loop periods, but got {1 / period_s:g} Hz"
                              f" ({name}: {cycles[name]} ms = {ratio:g} periods)")
        out.append((name, fid, every, i % every))
    return out


class TxScheduler:
    """Sends the status messages due on cycle ``k`` through ``send(encoder, data) -> None``.

    ``providers`` maps message names to zero-argument callables returning the values in
    :data:`TX_SIGNALS` order. Encoders are built once here.
    """

    __slots__ = ("entries", "hyper", "slots", "send", "schedule", "sent")

    def __init__(self, codec, period_s: float, providers: dict[str, Callable[[], list]],
                 send: Callable):
        self.schedule = tx_schedule(codec, period_s)
        missing = [n for n, *_ in self.schedule if n not in providers]
        if missing:
            raise ConfigError(f"status messages: expected a value provider for "
                              f"{', '.join(missing)}, but it is missing")
        self.entries = tuple((codec.encoder(n, TX_SIGNALS[n]), providers[n])
                             for n, *_ in self.schedule)
        hyper = 1
        for _, _, every, _ in self.schedule:
            hyper = hyper * every // math.gcd(hyper, every)
        self.hyper = hyper
        self.slots = tuple(
            tuple(i for i, (_, _, every, phase) in enumerate(self.schedule)
                  if s % every == phase)
            for s in range(hyper))
        self.send = send
        self.sent = [0] * len(self.schedule)

    def due(self, k: int) -> tuple[str, ...]:
        """Names of the messages sent on cycle ``k`` (tests, docs)."""
        return tuple(self.schedule[i][0] for i in self.slots[k % self.hyper])

    def run(self, k: int) -> int:
        """Encode and send what is due on cycle ``k``; returns the number of frames."""
        idx = self.slots[k % self.hyper]
        if not idx:
            return 0
        entries, send, sent = self.entries, self.send, self.sent
        for i in idx:
            enc, provide = entries[i]
            send(enc, enc.encode(provide()))
            sent[i] += 1
        return len(idx)
