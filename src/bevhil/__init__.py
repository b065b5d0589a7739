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


def simulate(*args, **kwargs):
    """Offline simulation; see :func:`bevhil.sim.offline.simulate`."""
    from bevhil.sim.offline import simulate as _simulate

    return _simulate(*args, **kwargs)


__all__.append("simulate")
