"""bevhil's plant as an FMI 2.0 co-simulation slave (pythonfmu).

:func:`bevhil.fmi.export.build_fmu` packs a two-line script subclassing
:class:`PlantSlave` with the configuration (``resources/bevhil-config.json``) into an FMU.
The FMU runs in any FMI 2.0 importer whose Python has bevhil installed (pythonfmu FMUs
embed a Python interpreter call, not the model's code): the slave steps the same
:class:`bevhil.sim.plant.Plant` as ``bevhil run``, at the fixed step
``simulation.step_s``; a communication step must be a whole number of them.
"""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path
from xml.etree.ElementTree import Element, SubElement

from pythonfmu import Boolean, Fmi2Causality, Fmi2Initial, Fmi2Slave, Fmi2Variability, Integer, Real, String
from pythonfmu.default_experiment import DefaultExperiment

from bevhil.config import config_from_dict
from bevhil.errors import FmuError
from bevhil.fmi import TERRAINS
from bevhil.fmi import variables as fv
from bevhil.fmi.export import CONFIG_RESOURCE
from bevhil.plant import indices as ix
from bevhil.sim.plant import Plant
from bevhil.sim.scenarios import get_scenario

#: Messages go to Python's logging, not pythonfmu's FMI logger: pythonfmu 0.7's log path
#: corrupts the interpreter's memory when the FMU runs inside a Python importer (fmpy,
#: bevhil's FmuPlant) and the garbage collector crashes later.
log = logging.getLogger(__name__)

_KINDS = {"real": Real, "integer": Integer, "boolean": Boolean, "string": String}
_FIXED = Fmi2Variability.fixed


def _child(root: Element, tag: str) -> Element:
    """The ``tag`` element of the model description (pythonfmu always writes it)."""
    el = root.find(tag)
    if el is None:
        raise FmuError(f"modelDescription.xml: expected a {tag} element, but pythonfmu wrote none")
    return el


class PlantSlave(Fmi2Slave):
    """The plant: inputs :data:`bevhil.fmi.variables.INPUTS`, outputs ``OUTPUTS``, the
    configuration's plant sections as parameters ``section.key`` plus ``terrain``."""

    author = "bevhil developers"
    license = "MIT"
    description = ("Battery-electric-vehicle powertrain (Seaman & McPhee 2010): Li-ion pack, "
                   "DC/DC converter, DC motor, 1-D vehicle; fixed-step RK4 (bevhil)")

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        res = Path(self.resources) if self.resources else Path(".")
        with open(res / CONFIG_RESOURCE) as fh:
            self._base = json.load(fh)
        self._terrain = self._base.pop("_terrain", "hard")
        self.default_experiment = DefaultExperiment(
            start_time=0.0, stop_time=30.0, step_size=self._base["simulation"]["step_s"])
        self._par = {}
        for prm in fv.parameters():
            self._par[prm.name] = self._base.get(prm.section, {}).get(prm.key)
            self.register_variable(_KINDS[prm.kind](
                prm.name, causality=Fmi2Causality.parameter, variability=_FIXED,
                description=prm.description, getter=self._getter(prm.name),
                setter=self._setter(prm.name)), nested=False)
        self.register_variable(String(
            "terrain", causality=Fmi2Causality.parameter, variability=_FIXED,
            description="grade table: " + ", ".join(TERRAINS),
            getter=lambda: self._terrain, setter=self._set_terrain), nested=False)
        # inputs, held over a communication step
        self.mode = 0
        self.torque_request_nm = 0.0
        self.speed_request_rad_s = 0.0
        self.pack_current_request_a = 0.0
        self.grade_override = False
        self.grade_override_rad = 0.0
        self.terrain_clock = True
        self._clock_started = False
        for s in fv.INPUTS:
            self.register_variable(_KINDS[s.kind](
                s.name, causality=Fmi2Causality.input, description=s.description,
                variability=(Fmi2Variability.continuous if s.kind == "real"
                             else Fmi2Variability.discrete)), nested=False)
        self._plant = self._make_plant()
        for s in fv.OUTPUTS:
            self.register_variable(_KINDS[s.kind](
                s.name, causality=Fmi2Causality.output, variability=(
                    Fmi2Variability.continuous if s.kind == "real"
                    else Fmi2Variability.discrete),
                initial=Fmi2Initial.calculated, description=s.description,
                getter=self._output(s)), nested=False)

    # ---- variables ----
    def _getter(self, name):
        return lambda: self._par[name]

    def _setter(self, name):
        def put(v):
            self._par[name] = v
        return put

    def _set_terrain(self, v):
        self._terrain = str(v)

    def _output(self, s):
        if s.kind == "integer":
            return lambda: int(self._plant_arrays[s.array][s.index])
        return lambda: float(self._plant_arrays[s.array][s.index])

    def _make_plant(self) -> Plant:
        data = json.loads(json.dumps(self._base))
        for prm in fv.parameters():
            data.setdefault(prm.section, {})[prm.key] = self._par[prm.name]
        cfg = config_from_dict(data, "FMU parameters")
        if self._terrain not in TERRAINS:
            raise ValueError(f"terrain: expected one of {', '.join(TERRAINS)}, but got "
                             f"{self._terrain!r}")
        plant = Plant(cfg, cfg.simulation.step_s,
                      get_scenario(self._terrain, cfg.terrain.grade_index))
        plant.u[ix.U_BRAKE_BLEND] = 1.0 if cfg.vehicle.friction_brake else 0.0
        self._plant_arrays = {"x": plant.x, "y": plant.y}
        self._clock_started = False
        return plant

    # ---- FMI ----
    def exit_initialization_mode(self):
        self._plant = self._make_plant()
        self._plant.warm_up()

    def do_step(self, current_time: float, step_size: float) -> bool:
        plant = self._plant
        h = plant.step_s
        n = round(step_size / h)
        if n < 1 or abs(n * h - step_size) > 1e-9 * max(1.0, step_size):
            log.error("doStep: expected a communication step that is a whole number of the "
                      "fixed step %g s, but got %g s", h, step_size)
            return False
        # fmi2Reset builds a new instance (pythonfmu), so no reset hook is needed here
        u = plant.u
        u[ix.U_MODE] = float(self.mode)
        u[ix.U_TORQUE] = self.torque_request_nm
        u[ix.U_SPEED] = self.speed_request_rad_s
        u[ix.U_PACK_CURRENT] = self.pack_current_request_a
        u[ix.U_GRADE] = float(self.grade_override_rad) if self.grade_override else math.nan
        plant.t = current_time
        if self.terrain_clock and not self._clock_started:
            plant.start_terrain_clock()
            self._clock_started = True
        for _ in range(n):
            if not plant.step():
                log.error("doStep at t = %.6f s: non-finite plant state (rolled back)", plant.t)
                return False
        return True

    # ---- model description: units and initial unknowns (pythonfmu writes neither) ----
    def to_xml(self, model_options: dict | None = None) -> Element:
        root: Element = super().to_xml({} if model_options is None else model_options)
        units = {p.name: p.unit for p in fv.parameters() if p.unit}
        units.update({s.name: s.unit for s in fv.OUTPUTS + fv.INPUTS
                      if s.unit != "1" and s.kind == "real"})
        used = []
        for sv in _child(root, "ModelVariables"):
            unit = units.get(sv.get("name", ""))
            real = sv.find("Real")
            if unit and real is not None:
                real.set("unit", unit)
                if unit not in used:
                    used.append(unit)
        defs = Element("UnitDefinitions")
        for u in used:
            SubElement(defs, "Unit", name=u)
        root.insert(list(root).index(_child(root, "CoSimulation")) + 1, defs)
        structure = _child(root, "ModelStructure")
        init = SubElement(structure, "InitialUnknowns")
        for i, sv in enumerate(_child(root, "ModelVariables")):
            if sv.get("causality") == "output":
                SubElement(init, "Unknown", index=str(i + 1))
        return root
