"""FMI 2.0 co-simulation, both directions (docs/fmi.md).

* export: :func:`bevhil.fmi.export.build_fmu` (``bevhil fmu``), the slave in
  :mod:`bevhil.fmi.slave` (pythonfmu);
* import: :class:`bevhil.fmi.plant.FmuPlant` (fmpy) behind the plant interface the loop and
  ``bevhil simulate`` use, its variables named by :mod:`bevhil.fmi.mapping`.

pythonfmu and fmpy are the optional ``fmi`` extra: imported only where used.
"""

#: Terrain tables bevhil's FMU can select (its String parameter ``terrain``).
TERRAINS = ("hard", "gentle", "hill-up", "hill-down")
