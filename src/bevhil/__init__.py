"""bevhil: a real-time HIL plant simulator of a battery electric vehicle powertrain on CAN."""

__version__ = "0.1.0"

from bevhil.errors import BevhilError, BusError, ConfigError, DbcError, DeadlineError, ScenarioError

__all__ = [
    "BevhilError",
    "BusError",
    "ConfigError",
    "DbcError",
    "DeadlineError",
    "ScenarioError",
    "__version__",
]


def simulate(config=None, scenario="hill-up", *, step_s=None, record_every_s=None,
             driver_period_s=None, grade_index=None, initial_soc=None):
    """Offline simulation of a scenario; returns a :class:`bevhil.sim.trace.Trace`.

    See :func:`bevhil.sim.offline.simulate` (imported on first use: numba compiles there).
    """
    from bevhil.sim.offline import simulate as _simulate

    return _simulate(config, scenario, step_s=step_s, record_every_s=record_every_s,
                     driver_period_s=driver_period_s, grade_index=grade_index,
                     initial_soc=initial_soc)


__all__.append("simulate")
