"""The FMU interface of bevhil's plant: inputs, outputs and parameters, with units.

One table serves both directions: :mod:`bevhil.fmi.slave` exports these variables, and
:mod:`bevhil.fmi.plant` maps an imported FMU's variables onto the same *slots* of the
plant's packed buffer (``x``, ``y`` and ``u`` of :mod:`bevhil.plant.indices`), which the
node's encode kernels, the recorder's trace row and the status line read.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from bevhil.config.schema import SECTIONS
from bevhil.plant import indices as ix


@dataclass(frozen=True)
class Slot:
    """A plant quantity: ``array`` is "x", "y" or "u", ``index`` into it; SI ``unit``;
    ``kind`` its FMI type: real, integer or boolean."""

    name: str
    array: str
    index: int
    unit: str
    description: str
    kind: str = "real"


#: Outputs of the plant (what an FMU plant must or may provide), SI units.
OUTPUTS: tuple[Slot, ...] = (
    Slot("soc", "x", ix.X_SOC, "1", "state of charge, fraction 0..1"),
    Slot("pack_voltage_v", "y", ix.Y_PACK_V, "V", "pack terminal voltage"),
    Slot("pack_current_a", "y", ix.Y_PACK_I, "A", "pack current, positive = discharge"),
    Slot("motor_voltage_v", "y", ix.Y_MOTOR_V, "V", "motor terminal voltage"),
    Slot("motor_current_a", "y", ix.Y_MOTOR_I, "A", "motor armature current"),
    Slot("motor_speed_rad_s", "y", ix.Y_OMEGA, "rad/s", "motor shaft speed"),
    Slot("motor_torque_nm", "y", ix.Y_TORQUE, "N.m", "motor electromagnetic torque"),
    Slot("vehicle_speed_m_s", "y", ix.Y_SPEED, "m/s", "vehicle speed"),
    Slot("position_m", "x", ix.X_POS, "m", "position along the road"),
    Slot("elevation_m", "x", ix.X_ELEV, "m", "elevation"),
    Slot("grade_rad", "y", ix.Y_GRADE, "rad", "road grade angle"),
    Slot("brake_force_n", "y", ix.Y_BRAKE_F, "N", "friction-brake force at the wheels"),
    Slot("cell_voltage_v", "y", ix.Y_VCELL, "V", "cell terminal voltage"),
    Slot("open_circuit_voltage_v", "y", ix.Y_VOC, "V", "pack open-circuit voltage"),
    Slot("max_discharge_current_a", "y", ix.Y_IDIS_LIM, "A",
         "pack discharge current available now"),
    Slot("max_charge_current_a", "y", ix.Y_ICHG_LIM, "A", "pack charge current accepted now"),
    Slot("pack_power_demand_w", "y", ix.Y_P_PACK, "W", "power asked of the pack by the converter"),
    Slot("converter_loss_w", "y", ix.Y_P_CONV, "W", "converter loss"),
    Slot("current_reference_a", "y", ix.Y_I_REF, "A", "motor current reference after limits"),
    Slot("cap_energy_j", "y", ix.Y_E_CAP, "J", "energy in the two RC capacitors"),
    Slot("flags", "y", ix.Y_FLAGS, "1", "limit flags (bits, docs/model.md)", kind="integer"),
    Slot("v_ts_v", "x", ix.X_VTS, "V", "pack short-time-constant RC voltage"),
    Slot("v_tl_v", "x", ix.X_VTL, "V", "pack long-time-constant RC voltage"),
    Slot("speed_loop_integrator_a", "x", ix.X_ZSPD, "A", "speed-mode PI integrator"),
    Slot("e_pack_j", "x", ix.X_E_PACK, "J", "energy out of the pack terminals"),
    Slot("e_copper_j", "x", ix.X_E_CU, "J", "motor copper loss"),
    Slot("e_converter_j", "x", ix.X_E_CONV, "J", "converter loss"),
    Slot("e_brake_j", "x", ix.X_E_BRAKE, "J", "friction-brake dissipation"),
    Slot("e_resist_j", "x", ix.X_E_RES, "J", "rolling resistance and drag dissipation"),
    Slot("e_battery_loss_j", "x", ix.X_E_BATT, "J", "pack internal loss"),
    Slot("e_chemical_j", "x", ix.X_E_CHEM, "J", "chemical energy out of the capacity circuit"),
    Slot("e_cap_var_j", "x", ix.X_E_CVAR, "J", "RC energy moved by the SOC-dependent capacitance"),
)
OUTPUT = {s.name: s for s in OUTPUTS}

#: Inputs of the plant: what the node (or an offline driver) sets before each step.
#: ``mode`` is :data:`bevhil.plant.indices` MODE_* (0 off, 1 torque, 2 speed, 3 pack
#: current). ``grade_override`` / ``grade_override_rad`` carry u[U_GRADE] (NaN = the
#: terrain table). ``terrain_clock`` (Boolean): a time-indexed terrain starts the first
#: step it is true (the HIL node sets it when the ECU first engages).
INPUTS: tuple[Slot, ...] = (
    Slot("mode", "u", ix.U_MODE, "1", "0 off, 1 torque, 2 speed, 3 pack current", kind="integer"),
    Slot("torque_request_nm", "u", ix.U_TORQUE, "N.m", "motor torque request (mode 1)"),
    Slot("speed_request_rad_s", "u", ix.U_SPEED, "rad/s", "motor speed request (mode 2)"),
    Slot("pack_current_request_a", "u", ix.U_PACK_CURRENT, "A",
         "pack current demand, positive = discharge (mode 3)"),
    Slot("grade_override", "u", ix.U_GRADE, "1", "hold the grade at grade_override_rad",
         kind="boolean"),
    Slot("grade_override_rad", "u", ix.U_GRADE, "rad", "road grade while grade_override"),
    Slot("terrain_clock", "s", 0, "1", "start a time-indexed terrain at the first step this is "
         "true", kind="boolean"),
)
INPUT = {s.name: s for s in INPUTS}

#: Config sections that parameterise the plant (exported as FMU parameters).
PLANT_SECTIONS = ("battery", "converter", "motor", "vehicle", "limits", "terrain", "simulation")

#: Units by key suffix, longest first (bevhil's keys carry their unit: docs/model.md).
_SUFFIX_UNITS = (
    ("_w_per_a2", "W/A2"), ("_w_per_a", "W/A"), ("_a_per_rad_s", "A.s/rad"),
    ("_a_per_rad", "A/rad"), ("_kg_m2", "kg.m2"), ("_kg_m3", "kg/m3"), ("_m_s2", "m/s2"),
    ("_m_s", "m/s"), ("_m2", "m2"), ("_ohm", "Ohm"), ("_rpm", "rpm"), ("_kg", "kg"),
    ("_ah", "A.h"), ("_h", "H"), ("_v", "V"), ("_a", "A"), ("_w", "W"), ("_s", "s"),
    ("_m", "m"), ("_n", "N"),
)


def unit_of(key: str) -> str | None:
    """The unit a config key's suffix names (``mass_kg`` -> ``kg``), None when it has none."""
    for suffix, unit in _SUFFIX_UNITS:
        if key.endswith(suffix):
            return unit
    return None


@dataclass(frozen=True)
class Param:
    """One config value as the FMU parameter ``section.key``; ``kind``: real, integer,
    boolean or string."""

    name: str
    section: str
    key: str
    kind: str
    unit: str | None
    description: str


def parameters() -> tuple[Param, ...]:
    """Every scalar key of :data:`PLANT_SECTIONS`, in schema order."""
    out = []
    for sec in PLANT_SECTIONS:
        for f in dataclasses.fields(SECTIONS[sec]):
            check = f.metadata["check"]
            kind = {"number": "real", "integer": "integer", "bool": "boolean",
                    "string": "string", "choice": "string"}.get(check.kind)
            if kind is None:
                continue
            doc = f.metadata.get("doc") or ""
            if check.kind == "choice":
                doc = (doc + "; " if doc else "") + "one of " + ", ".join(check.choices)
            out.append(Param(f"{sec}.{f.name}", sec, f.name, kind,
                             unit_of(f.name) if kind == "real" else None,
                             doc or f"{sec}.{f.name} of the bevhil configuration"))
    return tuple(out)
