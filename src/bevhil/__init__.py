"""bevhil: a real-time HIL plant simulator of a battery electric vehicle powertrain on CAN."""

__version__ = "0.1.0"

import os
from typing import TYPE_CHECKING

from bevhil.errors import BevhilError, BusError, ConfigError, DbcError, DeadlineError, ScenarioError

if TYPE_CHECKING:  # annotations only: importing these here would load numpy and numba
    from bevhil.config import Config
    from bevhil.sim.offline import Trace

__all__ = [
    "BevhilError",
    "BusError",
    "ConfigError",
    "DbcError",
    "DeadlineError",
    "ScenarioError",
    "__version__",
]


def simulate(config: "Config | str | os.PathLike | None" = None, scenario: str = "hill-up", *,
             step_s: float | None = None, record_every_s: float | None = None,
             driver_period_s: float | None = None, grade_index: str | None = None,
             initial_soc: float | None = None) -> "Trace":
    """Run a scenario offline, faster than real time, and return its Trace.

    config: a Config, a TOML file, the name of a shipped config ("paper-2010",
        "bev-realistic"), or None for the paper's car.
    scenario: "hard", "gentle", "hill-up", "hill-down" (30 s, Figs. 5-7 of the paper) or
        "pulse-discharge" (one cell, pulsed constant-current discharge, Fig. 4).
    step_s: RK4 step in s, at most 0.1 (default: the scenario's, else the config's
        simulation.step_s).
    record_every_s: trace row period in s, a whole number of steps (default: every step;
        pulse-discharge: 1 s).
    driver_period_s: speed-PID sample period in s, a whole number of steps (default: the
        config's driver.period_s).
    grade_index: "time" (the paper) or "distance": what the terrain table is indexed by
        (default: the config's terrain.grade_index).
    initial_soc: state of charge at t = 0, 0..1 (default: the config's).

    The Trace holds numpy arrays in SI units by column name (tr["soc"], tr["t_s"], ...),
    tr.energy_balance(), tr.to_csv(path). Bad values raise bevhil.errors.ConfigError with
    one line naming the parameter. numba compiles (or loads from its cache) the kernel on
    the first call.
    """
    # imported on use: the kernels load numpy and numba (~2 s), and `import bevhil` (the CLI,
    # `bevhil --version`) stays light
    from bevhil.sim.offline import simulate as _simulate  # noqa: PLC0415

    return _simulate(config, scenario, step_s=step_s, record_every_s=record_every_s,
                     driver_period_s=driver_period_s, grade_index=grade_index,
                     initial_soc=initial_soc)


__all__.append("simulate")
