"""Which FMU variable is which plant input and output: the ``[plant] fmu_mapping`` TOML.

.. code-block:: toml

    [inputs]            # plant input slot = "FMU variable"
    torque_request_nm = "drive.tau_ref"
    [outputs]           # plant output slot = "FMU variable"
    soc = "battery.SOC"
    vehicle_speed_m_s = "car.v"
    [parameters]        # "FMU parameter" = start value
    "car.m" = 1500.0

Slots are the names of :mod:`bevhil.fmi.variables` (SI units); without a mapping file every
slot whose name the FMU has (bevhil's own FMU) is mapped. Checked against the FMU's
modelDescription.xml when it loads: a one-line ConfigError names file, key, what was
expected and what came.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from bevhil.config import Config
from bevhil.config.fields import show
from bevhil.config.load import read_toml
from bevhil.errors import ConfigError, FmuError
from bevhil.fmi import variables as fv

#: Outputs an FMU plant must provide (the node's command monitor and the trace need them).
REQUIRED_OUTPUTS = ("soc", "vehicle_speed_m_s")
#: At least one of these inputs must be mapped.
COMMAND_INPUTS = ("torque_request_nm", "speed_request_rad_s")


class ScalarVariable(Protocol):
    """What is read of one of fmpy's ``ScalarVariable`` objects (fmpy has no type stubs)."""

    name: str
    type: str  # Real, Integer, Boolean, String, Enumeration
    causality: str
    valueReference: int


class ModelDescription(Protocol):
    """What is read of fmpy's ``ModelDescription`` here."""

    @property
    def modelVariables(self) -> Sequence[ScalarVariable]: ...


_TYPES = {"Real": "real", "Integer": "integer", "Boolean": "boolean", "String": "string",
          "Enumeration": "integer"}


@dataclass
class FmuMapping:
    """``inputs``/``outputs``: slot -> (value reference, FMI type); ``parameters``:
    (value reference, FMI type, value)."""

    source: str
    model_description: Any
    inputs: dict[str, tuple[int, str]] = field(default_factory=dict)
    outputs: dict[str, tuple[int, str]] = field(default_factory=dict)
    parameters: list[tuple[int, str, Any]] = field(default_factory=list)


def read_model_description(path: str | os.PathLike) -> Any:
    """fmpy's model description of the FMU at ``path``, checked: FMI 2.0, co-simulation."""
    from fmpy import read_model_description as rmd  # noqa: PLC0415 (optional dependency: the fmi extra)

    p = Path(path)
    if not p.is_file():
        raise FmuError(f"plant.fmu: expected an existing FMU file, but {str(p)!r} does not exist")
    try:
        md = rmd(str(p), validate=True)
    except Exception as exc:  # fmpy raises zip, XML and validation errors of every kind
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise FmuError(f"{p}: expected a valid FMU, but got: {first}") from None
    if md.fmiVersion != "2.0":
        raise FmuError(f"{p}: expected an FMI 2.0 FMU, but got FMI {md.fmiVersion}")
    if md.coSimulation is None:
        raise FmuError(f"{p}: expected a co-simulation FMU, but it is model exchange only")
    return md


def load_fmu_mapping(cfg: Config, fmu_path: str | os.PathLike) -> FmuMapping:
    """The mapping of ``plant.fmu_mapping`` (relative to the config's folder, then cwd),
    or by name when it is not set."""
    md = read_model_description(fmu_path)
    name = cfg.plant.fmu_mapping
    if name is None:
        return mapping_by_name(md, str(fmu_path))
    path = resolve_near_config(name, cfg.source, "plant.fmu_mapping")
    return mapping_from_dict(read_toml(path), md, str(path))


def resolve_near_config(name: str, config_source: str, key: str) -> Path:
    """``name`` relative to the config file's folder, else to the cwd; ConfigError if neither."""
    p = Path(name)
    tried = [p] if p.is_absolute() else []
    if not p.is_absolute():
        if config_source and not config_source.startswith("<"):
            tried.append(Path(config_source).resolve().parent / p)
        tried.append(Path.cwd() / p)
    for cand in tried:
        if cand.is_file():
            return cand
    raise ConfigError(f"{config_source}: {key}: expected an existing file, but {name!r} is "
                      f"not in {', '.join(str(c.parent) for c in tried)}")


def _variables(md: ModelDescription) -> dict[str, ScalarVariable]:
    return {v.name: v for v in md.modelVariables}


def _check(src: str, key: str, var: ScalarVariable, want_causality: tuple[str, ...],
           slot: fv.Slot) -> tuple[int, str]:
    kind = _TYPES.get(var.type, var.type)
    if var.causality not in want_causality:
        raise ConfigError(f"{src}: {key}: expected an FMU variable of causality "
                          f"{' or '.join(want_causality)}, but {var.name!r} is {var.causality}")
    ok = kind == "real" or (slot.kind != "real" and kind in ("integer", "boolean"))
    if not ok:
        want = "Real" if slot.kind == "real" else "Real, Integer or Boolean"
        raise ConfigError(f"{src}: {key}: expected a {want} FMU variable, but {var.name!r} is "
                          f"{var.type}")
    return int(var.valueReference), kind


def mapping_from_dict(data: dict, md: ModelDescription, src: str) -> FmuMapping:
    """Validate a parsed mapping TOML against the model description ``md``."""
    tables = {"inputs": fv.INPUT, "outputs": fv.OUTPUT, "parameters": None}
    for t in data:
        if t not in tables:
            raise ConfigError(f"{src}: {t}: expected one of the tables inputs, outputs, "
                              f"parameters, but got an unknown table")
    mv = _variables(md)
    m = FmuMapping(src, md)
    for table, slots in (("inputs", fv.INPUT), ("outputs", fv.OUTPUT)):
        t = data.get(table, {})
        if not isinstance(t, dict):
            raise ConfigError(f"{src}: {table}: expected a table, but got {show(t)}")
        for slot, var in t.items():
            key = f"{table}.{slot}"
            if slot not in slots:
                raise ConfigError(f"{src}: {key}: expected one of the plant's {table} "
                                  f"({', '.join(slots)}), but got an unknown {table[:-1]}")
            if not isinstance(var, str) or var not in mv:
                raise ConfigError(f"{src}: {key}: expected the name of a variable of the FMU, "
                                  f"but got {show(var)}")
            caus = ("input",) if table == "inputs" else ("output", "local")
            (m.inputs if table == "inputs" else m.outputs)[slot] = _check(
                src, key, mv[var], caus, slots[slot])
    params = data.get("parameters", {})
    if not isinstance(params, dict):
        raise ConfigError(f"{src}: parameters: expected a table, but got {show(params)}")
    for var, value in params.items():
        key = f"parameters.{var}"
        v = mv.get(var)
        if v is None or v.causality != "parameter":
            raise ConfigError(f"{src}: {key}: expected a parameter of the FMU, but got "
                              f"{'no such variable' if v is None else 'causality ' + v.causality}")
        kind = _TYPES.get(v.type, v.type)
        good = {"real": isinstance(value, (int, float)) and not isinstance(value, bool),
                "integer": isinstance(value, int) and not isinstance(value, bool),
                "boolean": isinstance(value, bool), "string": isinstance(value, str)}[kind]
        if not good:
            raise ConfigError(f"{src}: {key}: expected a {v.type} value, but got {show(value)}")
        m.parameters.append((int(v.valueReference), kind,
                             float(value) if kind == "real" else value))
    _require(m, src)
    return m


def mapping_by_name(md: ModelDescription, src: str) -> FmuMapping:
    """Every slot whose name is a variable of the FMU with the right causality."""
    mv = _variables(md)
    data = {"inputs": {s: s for s in fv.INPUT if s in mv and mv[s].causality == "input"},
            "outputs": {s: s for s in fv.OUTPUT if s in mv and mv[s].causality == "output"}}
    return mapping_from_dict(data, md, src)


def _require(m: FmuMapping, src: str) -> None:
    for slot in REQUIRED_OUTPUTS:
        if slot not in m.outputs:
            raise ConfigError(f"{src}: outputs.{slot}: expected the FMU variable of the plant "
                              f"output {slot}, but none is mapped")
    if not any(s in m.inputs for s in COMMAND_INPUTS):
        raise ConfigError(f"{src}: inputs: expected the FMU variable of "
                          f"{' or '.join(COMMAND_INPUTS)}, but neither is mapped")
