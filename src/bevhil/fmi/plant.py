"""``FmuPlant``: an FMI 2.0 co-simulation FMU stepped with fmpy, behind :class:`Plant`.

The FMU's outputs are written into the same slots of the plant's packed buffer the built-in
plant fills (:mod:`bevhil.fmi.variables`), so the node's encode kernels, the trace row, the
status line and the reports read an FMU plant exactly as they read the built-in one; its
inputs come from the slots the node's command kernel writes (``u``). Each step is one
``fmi2SetReal``/``SetInteger``/``SetBoolean`` per type, one ``fmi2DoStep`` of the fixed
step, one ``fmi2GetReal``/``GetInteger``: ctypes calls on arrays made once (fmpy's own
``getReal`` builds lists per call).
"""

from __future__ import annotations

import ctypes
import importlib
import math
import os
import shutil
import sys
from pathlib import Path
from typing import Any

import numpy as np

from bevhil.config import Config
from bevhil.errors import ConfigError, FmuError
from bevhil.fmi import variables as fv
from bevhil.fmi.mapping import FmuMapping, load_fmu_mapping, resolve_near_config
from bevhil.plant import indices as ix
from bevhil.sim.plant import Plant
from bevhil.sim.scenarios import Scenario

_OK_STATUS = 1  # fmi2OK, fmi2Warning
_STATUS = {2: "fmi2Discard", 3: "fmi2Error", 4: "fmi2Fatal", 5: "fmi2Pending"}
_KIND = {"Real": "real", "Integer": "integer", "Enumeration": "integer", "Boolean": "boolean",
         "String": "string"}


def open_fmu_plant(cfg: Config, step_s: float, scenario: Scenario | None = None) -> FmuPlant:
    """The FMU of ``cfg.plant.fmu`` (relative to the config's folder, then cwd) with its
    ``plant.fmu_mapping``. An FMU with a String parameter ``terrain`` (bevhil's own) and no
    mapped value for it gets ``scenario``'s name: its grade table."""
    if cfg.plant.fmu is None:
        raise ConfigError("plant.fmu: expected the path of an FMU, but got none")
    path = resolve_near_config(cfg.plant.fmu, cfg.source, "plant.fmu")
    mapping = load_fmu_mapping(cfg, path)
    extra = {}
    if scenario is not None:
        var = {v.name: v for v in mapping.model_description.modelVariables}.get("terrain")
        set_by_mapping = var is not None and any(
            vr == var.valueReference for vr, _, _ in mapping.parameters)
        if var is not None and var.causality == "parameter" and var.type == "String" \
                and not set_by_mapping:
            extra["terrain"] = scenario.name
    return FmuPlant(cfg, step_s, path, mapping, terrain=scenario, parameters=extra)


class FmuPlant(Plant):
    """The FMU at ``path`` as the plant at the fixed step ``step_s``.

    ``mapping`` (default: :func:`bevhil.fmi.mapping.load_fmu_mapping` of the config's
    ``plant.fmu_mapping``, or the FMU's own variable names) names the FMU variables of the
    plant's inputs and outputs. Unmapped outputs read 0. The built-in plant's buffer holds
    the values (``x``, ``u``, ``y``, SI); its own kernels never step it.
    """

    #: stepped from Python: the loop runs the node's phases around :meth:`step`
    #: (:class:`bevhil.node.phases.ExternalPlantCycle`), on the python-can path
    external = True

    def __init__(self, cfg: Config, step_s: float, path: str | os.PathLike,
                 mapping: FmuMapping | None = None, terrain: Scenario | None = None,
                 parameters: dict | None = None):
        super().__init__(cfg, step_s, terrain)
        # fmpy is optional (the fmi extra): imported only for an FMU plant
        from fmpy import extract  # noqa: PLC0415 (optional dependency: the fmi extra)
        from fmpy.fmi2 import FMU2Slave  # noqa: PLC0415 (optional dependency: the fmi extra)

        self.path = Path(path)
        self.mapping = mapping if mapping is not None else load_fmu_mapping(cfg, self.path)
        md = self.mapping.model_description
        self._extra = []  # parameters by name from the caller, after the mapping's own
        mv = {v.name: v for v in md.modelVariables}
        for name, value in (parameters or {}).items():
            v = mv.get(name)
            if v is None or v.causality != "parameter":
                raise FmuError(f"{self.path}: {name}: expected a parameter of the FMU, but it "
                               f"has none of that name")
            self._extra.append((int(v.valueReference), _KIND[v.type], value))
        self._dir = extract(str(self.path))
        self.fmu = FMU2Slave(guid=md.guid, unzipDirectory=self._dir,
                             modelIdentifier=md.coSimulation.modelIdentifier,
                             instanceName="bevhil_plant")
        self._fn = self.fmu._functions
        #: fmi2DoStep calls made (accepted or not)
        self.steps = 0
        self.x[:] = 0.0
        self.y[:] = 0.0
        self._build_io()
        self._instantiated = False
        self.start()
        self._closed = False

    # ---- set-up ----
    def _build_io(self) -> None:
        m = self.mapping
        buf = self.buf
        base = {"x": self.x, "y": self.y, "u": self.u}

        def off(slot):  # offset of a slot in self.buf
            return (base[slot.array].ctypes.data - buf.ctypes.data) // 8 + slot.index

        vr_t = ctypes.POINTER(ctypes.c_uint)
        # (FMI function, value references, their pointer, values, their pointer, ...): the
        # arrays and ctypes pointers are made once; a step passes them as they are
        self._getters: list[tuple] = []
        for kind, fname, ct, dt in (("real", "fmi2GetReal", ctypes.c_double, np.float64),
                                    ("integer", "fmi2GetInteger", ctypes.c_int, np.int32)):
            rows = [(vr, off(fv.OUTPUT[name])) for name, (vr, k) in m.outputs.items()
                    if k == kind]
            if not rows:
                continue
            vrs = np.array([r[0] for r in rows], dtype=np.uint32)
            vals = np.zeros(len(rows), dtype=dt)
            self._getters.append((fname, vrs, vrs.ctypes.data_as(vr_t), len(rows), vals,
                                  vals.ctypes.data_as(ctypes.POINTER(ct)),
                                  np.array([r[1] for r in rows], dtype=np.intp)))
        self._setters: list[tuple] = []
        for kind, fname, ct, dt in (("real", "fmi2SetReal", ctypes.c_double, np.float64),
                                    ("integer", "fmi2SetInteger", ctypes.c_int, np.int32),
                                    ("boolean", "fmi2SetBoolean", ctypes.c_int, np.int32)):
            in_rows = [(name, vr) for name, (vr, k) in m.inputs.items() if k == kind]
            if not in_rows:
                continue
            vrs = np.array([r[1] for r in in_rows], dtype=np.uint32)
            vals = np.zeros(len(in_rows), dtype=dt)
            self._setters.append((fname, vrs, vrs.ctypes.data_as(vr_t), len(in_rows), vals,
                                  vals.ctypes.data_as(ctypes.POINTER(ct)),
                                  tuple(r[0] for r in in_rows)))
        self._engaged = False

    def start(self) -> None:
        """Instantiate (or reset) the FMU, apply the mapped parameters, initialise at t = 0."""
        fmu = self.fmu
        if self._instantiated:
            self._call_checked("fmi2Reset", fmu.component)
        else:
            prepare_python_slave(self._dir)
            try:
                fmu.instantiate(loggingOn=False)
            except Exception:  # fmpy raises a bare Exception when fmi2Instantiate fails
                raise FmuError(f"{self.path}: fmi2Instantiate: expected an instance, but the "
                               f"FMU returned none") from None
            self._instantiated = True
        m = self.mapping
        for vr, kind, value in m.parameters + self._extra:
            {"real": fmu.setReal, "integer": fmu.setInteger, "boolean": fmu.setBoolean,
             "string": fmu.setString}[kind]([vr], [value])
        self._call_checked("fmi2SetupExperiment", fmu.component, 0, 0.0, 0.0, 0, 0.0)
        self._call_checked("fmi2EnterInitializationMode", fmu.component)
        self._call_checked("fmi2ExitInitializationMode", fmu.component)
        self.t = 0.0
        self._engaged = False
        self._read_outputs()

    # ---- the step ----
    def _call_checked(self, name: str, *args: Any) -> None:
        st = self._fn[name](*args)
        if st > _OK_STATUS:
            raise FmuError(f"{self.path}: {name}: expected status OK, but got "
                           f"{_STATUS.get(st, st)}")

    def _write_inputs(self) -> None:
        u = self.u
        fn = self._fn
        comp = self.fmu.component
        for fname, _, vr_p, n, vals, val_p, names in self._setters:
            for i, name in enumerate(names):
                vals[i] = self._input_value(name, u)
            st = fn[fname](comp, vr_p, n, val_p)
            if st > _OK_STATUS:
                raise FmuError(f"{self.path}: {fname}: expected status OK, but got {st}")

    def _input_value(self, name: str, u: np.ndarray) -> float:
        if name == "grade_override":
            return 0.0 if math.isnan(u[ix.U_GRADE]) else 1.0
        if name == "grade_override_rad":
            g = u[ix.U_GRADE]
            return 0.0 if math.isnan(g) else g
        if name == "terrain_clock":
            return 1.0 if self._engaged else 0.0
        v: float = u[fv.INPUT[name].index]
        return v

    def _read_outputs(self) -> None:
        buf = self.buf
        fn = self._fn
        comp = self.fmu.component
        for fname, _, vr_p, n, vals, val_p, offs in self._getters:
            st = fn[fname](comp, vr_p, n, val_p)
            if st > _OK_STATUS:
                raise FmuError(f"{self.path}: {fname}: expected status OK, but got {st}")
            buf[offs] = vals

    def engage(self) -> None:
        """The ECU engaged: ``terrain_clock`` (when mapped) is true from the next step on."""
        self._engaged = True

    def step(self) -> bool:
        """One ``fmi2DoStep`` of :attr:`step_s` with the inputs of :attr:`u`; False when the
        FMU refused it (discard, error): the outputs then stay as they were."""
        self._write_inputs()
        st = self._fn["fmi2DoStep"](self.fmu.component, self.t, self.step_s, 1)
        self.steps += 1
        self.t += self.step_s
        if st > _OK_STATUS:
            self.nonfinite_steps += 1
            return False
        self._read_outputs()
        return True

    def refresh(self) -> None:
        """Read the FMU's outputs (no step)."""
        if getattr(self, "_instantiated", False):
            self._read_outputs()

    def warm_up(self) -> None:
        """Nothing to compile: the FMU was initialised in the constructor."""

    def reset(self) -> None:
        """fmi2Reset, then the same initialisation as at the start (t = 0)."""
        self.u[ix.U_GRADE] = math.nan
        self.x[:] = 0.0
        self.y[:] = 0.0
        self.start()

    def set_soc(self, soc: float) -> None:
        raise FmuError(f"{self.path}: set_soc: expected the built-in plant, but an FMU plant's "
                       f"SOC is its own state (set its parameters instead)")

    def start_terrain_clock(self) -> None:
        self.engage()

    def close(self) -> None:
        """Terminate and free the FMU instance and remove its extracted files (the library
        stays loaded until the process ends)."""
        if self._closed:
            return
        self._closed = True
        try:
            self._fn["fmi2Terminate"](self.fmu.component)
        finally:
            # fmi2FreeInstance, but the shared library stays loaded: unloading it under a
            # running interpreter (a pythonfmu FMU's objects live in it) crashes the GC later
            self._fn["fmi2FreeInstance"](self.fmu.component)
            _forget_python_slave(self._dir)
            shutil.rmtree(self._dir, ignore_errors=True)


def prepare_python_slave(unzipped: str | os.PathLike) -> None:
    """Before fmi2Instantiate of a pythonfmu FMU (extracted at ``unzipped``): import its
    slave module afresh and add the one reference to the module's dict that pythonfmu's
    instantiate (findClass, pythonfmu 0.7) releases without having taken it. Without it
    the dict is freed under the live module and the garbage collector crashes later. No
    effect on other FMUs."""
    res = Path(unzipped) / "resources"
    name_file = res / "slavemodule.txt"
    if not name_file.is_file():
        return
    _forget_python_slave(unzipped)
    name = name_file.read_text().strip()
    sys.path.insert(0, str(res))
    module = importlib.import_module(name)
    ctypes.pythonapi.Py_IncRef(ctypes.py_object(module.__dict__))  # the one it will drop


def _forget_python_slave(unzipped: str | os.PathLike) -> None:
    """A pythonfmu FMU runs in this interpreter: drop its slave module and resources folder
    from ``sys.modules``/``sys.path`` so the next instance imports its own (a module left
    from a freed instance is unusable and fmi2Instantiate fails). No effect on other FMUs."""
    res = Path(unzipped) / "resources"
    name_file = res / "slavemodule.txt"
    if not name_file.is_file():
        return
    sys.modules.pop(name_file.read_text().strip(), None)
    while str(res) in sys.path:
        sys.path.remove(str(res))
