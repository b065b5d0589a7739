"""The plant node's inputs and outputs: canonical names, SI units, and unit conversion.

Every quantity the node exchanges with a bus has one canonical name and one SI unit here.
A mapping binds a DBC signal to it; the signal's unit (the DBC's, or the mapping's
``unit``) picks the conversion: ``signal = factor * sign * SI + add``, or for a grade in
``%``, ``signal = 100 * tan(SI)``. Enumerations (plant state, mode, PlantControl action)
carry canonical small integers, mapped to the DBC's raw values by the mapping.
"""

from __future__ import annotations

import enum
import math

from bevhil.units import RPM_PER_RAD_S

__all__ = [
    "UNITS", "OUTPUTS", "INPUTS", "ENUMS", "CONV_LINEAR", "CONV_TAN_PCT", "conversion",
    "PLANT_STATES", "MODES", "CONTROL_ACTIONS", "output_index", "input_index",
    "PlantState", "Mode", "ControlCommand", "Fault",
]

_RPM = RPM_PER_RAD_S
#: Conversion kinds (tables.SG_CONV).
CONV_LINEAR = 0
CONV_TAN_PCT = 1  # grade angle (rad) <-> 100 * tan(angle) (%)

#: unit family (the SI unit) -> {unit spelling: factor from SI}
UNITS: dict[str, dict[str, float]] = {
    "V": {"V": 1.0, "mV": 1e3, "kV": 1e-3},
    "A": {"A": 1.0, "mA": 1e3, "kA": 1e-3},
    "W": {"W": 1.0, "kW": 1e-3, "MW": 1e-6},
    "N*m": {"N*m": 1.0, "Nm": 1.0, "N.m": 1.0, "N m": 1.0, "NM": 1.0, "kN*m": 1e-3, "kNm": 1e-3},
    "N": {"N": 1.0, "kN": 1e-3},
    "rad/s": {"rad/s": 1.0, "rpm": _RPM, "RPM": _RPM, "1/min": _RPM, "r/min": _RPM, "U/min": _RPM,
              "deg/s": 180.0 / math.pi, "rps": 1.0 / (2.0 * math.pi)},
    "m/s": {"m/s": 1.0, "km/h": 3.6, "kph": 3.6, "KPH": 3.6, "kmh": 3.6, "mph": 3.6 / 1.609344,
            "MPH": 3.6 / 1.609344},
    "m": {"m": 1.0, "km": 1e-3, "cm": 1e2, "mm": 1e3},
    "s": {"s": 1.0, "ms": 1e3, "us": 1e6, "min": 1.0 / 60.0, "h": 1.0 / 3600.0},
    "1": {"": 1.0, "1": 1.0, "-": 1.0, "%": 100.0},
    "rad": {"rad": 1.0, "deg": 180.0 / math.pi, "°": 180.0 / math.pi, "%": math.nan},
}

PLANT_STATES = ("init", "ready", "running", "safe_state", "fault")
MODES = ("off", "torque", "speed")
CONTROL_ACTIONS = ("noop", "set_grade", "release_grade", "set_soc", "reset", "pause", "resume")


class PlantState(enum.IntEnum):
    """The plant's state (canonical values; bevhil's DBC uses the same raw values)."""

    INIT = 0
    READY = 1
    RUNNING = 2
    SAFE_STATE = 3
    FAULT = 4


class Mode(enum.IntEnum):
    """The command's control mode."""

    OFF = 0
    TORQUE = 1
    SPEED = 2


class ControlCommand(enum.IntEnum):
    """PlantControl actions."""

    NOOP = 0
    SET_GRADE = 1
    RELEASE_GRADE = 2
    SET_SOC = 3
    RESET = 4
    PAUSE = 5
    RESUME = 6


class Fault(enum.IntFlag):
    """Command fault flags (bits of the ``faults`` output, PlantStatus signals)."""

    NONE = 0
    COMMAND_TIMEOUT = 1
    CHECKSUM_ERROR = 2
    COUNTER_ERROR = 4
    OUT_OF_RANGE = 8


#: enumeration name -> canonical members (index = canonical value)
ENUMS: dict[str, tuple[str, ...]] = {
    "plant_state": PLANT_STATES, "mode": MODES, "control_command": CONTROL_ACTIONS,
}

#: outputs: name -> (unit family or "flag"/"enum:<name>"/"count", description). Order = index.
OUTPUTS: dict[str, tuple[str, str]] = {
    "pack_voltage": ("V", "pack terminal voltage"),
    "pack_current": ("A", "pack current, positive = discharge"),
    "pack_power": ("W", "pack terminal power, positive = discharge"),
    "soc": ("1", "pack state of charge, fraction (\"%\" gives percent)"),
    "cell_voltage": ("V", "cell terminal voltage"),
    "open_circuit_voltage": ("V", "pack open-circuit voltage"),
    "max_discharge_current": ("A", "pack discharge current available now, >= 0"),
    "max_charge_current": ("A", "pack charge current accepted now, >= 0 (magnitude)"),
    "motor_speed": ("rad/s", "motor shaft speed, positive = forward"),
    "motor_torque": ("N*m", "motor shaft torque"),
    "motor_current": ("A", "motor current, positive = motoring"),
    "motor_voltage": ("V", "motor terminal voltage"),
    "vehicle_speed": ("m/s", "vehicle speed, negative when rolling back"),
    "position": ("m", "position along the road"),
    "odometer": ("m", "distance travelled since start or reset (sum of |motion|)"),
    "elevation": ("m", "elevation"),
    "grade": ("rad", "road grade in effect, positive = uphill (\"%\" gives 100 tan)"),
    "brake_force": ("N", "friction-brake force at the wheels"),
    "sim_time": ("s", "plant time since start or reset"),
    "lateness_max": ("s", "largest loop wake lateness over loop.status_window_s"),
    "plant_state": ("enum:plant_state", "Init, Ready, Running, SafeState, Fault"),
    "command_timeout": ("flag", "1 while in SafeState after the command timeout"),
    "checksum_error": ("flag", "a command with a bad checksum, length or format in the window"),
    "counter_error": ("flag", "a command with a repeated or jumping counter in the window"),
    "out_of_range": ("flag", "a command out of range, SNA or with reserved bits set in the window"),
    "overrun": ("flag", "the loop overran a deadline in the window"),
    "battery_limit": ("flag", "the battery current was limited in the window"),
    "faults": ("count", "the six flags above as bits 0..5"),
    "command_counter_echo": ("count", "alive counter of the last accepted command"),
}

#: inputs: name -> (unit family or kind, description). Order = index.
INPUTS: dict[str, tuple[str, str]] = {
    "torque_request": ("N*m", "requested motor shaft torque (mode torque)"),
    "speed_request": ("rad/s", "requested motor speed (mode speed)"),
    "mode": ("enum:mode", "off, torque or speed"),
    "enable": ("flag", "1 = power stage enabled"),
    "control_command": ("enum:control_command", "PlantControl action"),
    "grade_value": ("rad", "road grade for set_grade"),
    "soc_value": ("1", "state of charge for set_soc"),
}

_OUT_INDEX = {name: i for i, name in enumerate(OUTPUTS)}
_IN_INDEX = {name: i for i, name in enumerate(INPUTS)}
NOUT = len(OUTPUTS)
NIN = len(INPUTS)


def output_index(name: str) -> int:
    return _OUT_INDEX[name]


def input_index(name: str) -> int:
    return _IN_INDEX[name]


def conversion(family: str, unit: str) -> tuple[int, float] | None:
    """(kind, factor from SI) for *unit* of the SI *family*, or None if it does not fit.

    Spaces are ignored and a few spellings are folded (``Nm`` = ``N*m``).
    """
    table = UNITS.get(family)
    if table is None:
        return None
    key = unit.strip()
    if key not in table:
        key = key.replace(" ", "")
    if key not in table:
        return None
    factor = table[key]
    if family == "rad" and key == "%":
        return CONV_TAN_PCT, 1.0
    return CONV_LINEAR, factor
