"""Sweep specification: a TOML file validated like every config (configs/sweep-example.toml).

    [sweep]       base config, grid or random sample, seed, chunk size
    [metrics]     how metrics are computed (bevhil.sweep.metrics.MetricOptions)
    [parameters]  "section.key" = [values...]  or  {min = a, max = b, steps = n}

Errors are one line: ``<file>: <section>.<key>: expected <what>, but got <value>``.
A grid takes every combination (a range table gives ``steps`` evenly spaced values, ends
included); a random sample draws ``count`` configurations with ``numpy.random.default_rng
(seed)``: a list is sampled uniformly among its values, a range uniformly in [min, max]
(integers: uniformly among the integers in it).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bevhil.config import Config, config_from_dict, load_config, to_dict
from bevhil.config.fields import Check, boolean, build_section, choice, integer, num, pos, show
from bevhil.config.load import read_toml
from bevhil.config.schema import SECTIONS
from bevhil.errors import ConfigError
from bevhil.sweep.cycles import CYCLE_NAMES
from bevhil.sweep.metrics import KERNELS, PLANTS, MetricOptions

SWEEPABLE_SECTIONS = ("battery", "converter", "motor", "vehicle", "driver", "limits")


@dataclass(frozen=True)
class SweepSection:
    base: str = dataclasses.field(default="", metadata={
        "check": Check("string"), "doc": "base config TOML, relative to the spec; '' = defaults"})
    sample: str = choice("grid", ("grid", "random"))
    count: int = integer(100, lo=1, hi=10_000_000, doc="random: configurations to draw")
    seed: int = integer(0, lo=0, doc="random: seed of numpy.random.default_rng")
    chunk_size: int = integer(256, lo=1, hi=1_000_000, doc="configurations per batch/task")
    max_configurations: int = integer(1_000_000, lo=1, doc="refuse bigger grids")


@dataclass(frozen=True)
class MetricsSection:
    cycle: str = choice("hard", CYCLE_NAMES)
    step_s: float = num(0.01, lo=1e-4, hi=0.1)
    plant: str = choice("quasi-static", PLANTS)
    kernel: str = choice("lanes", KERNELS)
    accel_time_limit_s: float = num(60.0, lo=1.0, hi=600.0)
    grade_speed_kmh: float = num(50.0, lo=0.0, hi=300.0)
    full_torque_nm: float = num(math.nan, lo=0.0, lo_open=True)  # nan = not given
    soc_window_lo: float = num(math.nan, lo=0.0, hi=1.0)
    soc_window_hi: float = num(math.nan, lo=0.0, hi=1.0)
    top_speed_cap_kmh: float = pos(500.0)
    max_grade_pct: float = num(100.0, lo=0.0, lo_open=True, hi=1000.0)
    max_motor_speed_rpm: float = num(math.nan, lo=0.0, lo_open=True)
    plot: bool = boolean(True)


SPEC_SECTIONS = {"sweep": SweepSection, "metrics": MetricsSection}


@dataclass(frozen=True)
class Parameter:
    """One swept key: ``values`` for a list (or a grid range), or a random range."""

    section: str
    key: str
    check: Check
    values: tuple | None = None
    lo: float | None = None
    hi: float | None = None

    @property
    def name(self) -> str:
        return f"{self.section}.{self.key}"

    def listed(self) -> tuple:
        """``values``, which every parameter of a grid has."""
        assert self.values is not None, self.name
        return self.values

    def bounds(self) -> tuple[float, float]:
        """``(lo, hi)`` of a random range (a parameter without values)."""
        assert self.lo is not None and self.hi is not None, self.name
        return self.lo, self.hi


@dataclass(frozen=True)
class Spec:
    source: str
    sweep: SweepSection
    metrics: MetricsSection
    parameters: tuple[Parameter, ...]
    base: Config

    def options(self) -> MetricOptions:
        m = self.metrics

        def opt(v):
            return None if math.isnan(v) else v
        win = None
        if not (math.isnan(m.soc_window_lo) and math.isnan(m.soc_window_hi)):
            b = self.base.battery
            lo = b.soc_min if math.isnan(m.soc_window_lo) else m.soc_window_lo
            hi = b.soc_max if math.isnan(m.soc_window_hi) else m.soc_window_hi
            win = (lo, hi)
        return MetricOptions(cycle=m.cycle, step_s=m.step_s, plant=m.plant, kernel=m.kernel,
                             accel_time_limit_s=m.accel_time_limit_s,
                             grade_speed_kmh=m.grade_speed_kmh,
                             full_torque_nm=opt(m.full_torque_nm), soc_window=win,
                             top_speed_cap_kmh=m.top_speed_cap_kmh,
                             max_grade_pct=m.max_grade_pct,
                             max_motor_speed_rpm=opt(m.max_motor_speed_rpm))

    @property
    def size(self) -> int:
        if self.sweep.sample == "random":
            return self.sweep.count
        return math.prod(len(p.listed()) for p in self.parameters) if self.parameters else 1

    def points(self) -> list[dict[str, Any]]:
        """The configurations as {"section.key": value} dicts, in a fixed order."""
        if self.sweep.sample == "grid":
            names = [p.name for p in self.parameters]
            return [dict(zip(names, combo))
                    for combo in itertools.product(*(p.listed() for p in self.parameters))]
        rng = np.random.default_rng(self.sweep.seed)
        cols = {}
        for p in self.parameters:
            n = self.sweep.count
            if p.values is not None:
                idx = rng.integers(0, len(p.values), size=n)
                cols[p.name] = [p.values[i] for i in idx]
            elif p.check.kind == "integer":
                lo, hi = p.bounds()
                cols[p.name] = [int(v) for v in rng.integers(int(lo), int(hi) + 1, size=n)]
            else:
                lo, hi = p.bounds()
                cols[p.name] = [float(v) for v in rng.uniform(lo, hi, size=n)]
        return [{k: cols[k][i] for k in cols} for i in range(self.sweep.count)]

    def configs(self, points: list[dict[str, Any]] | None = None,
                start: int = 0) -> list[Config]:
        """Validated configurations for ``points`` (default: all), numbered from ``start``."""
        pts = self.points() if points is None else points
        base = to_dict(self.base)
        out = []
        for i, pt in enumerate(pts):
            data = {k: dict(v) for k, v in base.items()}
            for name, v in pt.items():
                sec, key = name.split(".", 1)
                data.setdefault(sec, {})[key] = v
            out.append(config_from_dict(data, f"{self.source}: configuration {start + i}"))
        return out


def _parameter(name: str, value: Any, sample: str, source: str) -> Parameter:
    where = f"{source}: parameters.{name}"
    sec, _, key = name.partition(".")
    if sec not in SWEEPABLE_SECTIONS or not key:
        raise ConfigError(f"{where}: expected a key \"section.key\" with section one of "
                          f"{', '.join(SWEEPABLE_SECTIONS)}, but got {show(name)}")
    fields = {f.name: f for f in dataclasses.fields(SECTIONS[sec])}
    if key not in fields:
        raise ConfigError(f"{where}: expected one of the known keys of [{sec}] "
                          f"({', '.join(sorted(fields))}), but got an unknown key")
    check: Check = fields[key].metadata["check"]
    if check.kind not in ("number", "integer", "bool"):
        raise ConfigError(f"{where}: expected a numeric or boolean key, but got a "
                          f"{check.kind} key")
    if isinstance(value, list):
        if not value:
            raise ConfigError(f"{where}: expected a non-empty list of values, but got []")
        for j, v in enumerate(value):
            if not check.ok(v):
                raise ConfigError(f"{where}[{j}]: expected {check.describe()}, but got {show(v)}")
        return Parameter(sec, key, check, values=tuple(check.convert(v) for v in value))
    if isinstance(value, dict) and check.kind != "bool":
        allowed = ("max", "min", "steps") if sample == "grid" else ("max", "min")
        for k in value:
            if k not in allowed:
                raise ConfigError(f"{where}.{k}: expected one of the known keys "
                                  f"({', '.join(allowed)}), but got an unknown key")
        for k in allowed:
            if k not in value:
                raise ConfigError(f"{where}: expected a table with {', '.join(allowed)}, "
                                  f"but got no {k}")
        for k in ("min", "max"):
            if not check.ok(value[k]):
                raise ConfigError(f"{where}.{k}: expected {check.describe()}, "
                                  f"but got {show(value[k])}")
        lo, hi = value["min"], value["max"]
        if not hi >= lo:
            raise ConfigError(f"{where}.max: expected a number >= min ({show(lo)}), "
                              f"but got {show(hi)}")
        if sample == "random":
            return Parameter(sec, key, check, lo=lo, hi=hi)
        steps = value["steps"]
        if not (isinstance(steps, int) and not isinstance(steps, bool) and steps >= 1):
            raise ConfigError(f"{where}.steps: expected an integer >= 1, but got {show(steps)}")
        grid = np.linspace(lo, hi, steps) if steps > 1 else np.array([lo])
        vals: tuple
        if check.kind == "integer":
            vals = tuple(dict.fromkeys(int(round(v)) for v in grid))
        else:
            vals = tuple(float(v) for v in grid)
        return Parameter(sec, key, check, values=vals)
    what = ("a list of true/false" if check.kind == "bool" else
            "a list of values or a table {min, max" + (", steps}" if sample == "grid" else "}"))
    raise ConfigError(f"{where}: expected {what}, but got {show(value)}")


def spec_from_dict(data: dict[str, Any], source: str = "<dict>",
                   root: str | os.PathLike | None = None) -> Spec:
    """Validate a parsed spec; ``root`` is the folder ``sweep.base`` is relative to."""
    known = ("sweep", "metrics", "parameters")
    for name in data:
        if name not in known:
            raise ConfigError(f"{source}: {name}: expected one of the known sections "
                              f"({', '.join(known)}), but got an unknown section")
    sw = build_section(SweepSection, data.get("sweep", {}), "sweep", source)
    mt = build_section(MetricsSection, data.get("metrics", {}), "metrics", source)
    params_tbl = data.get("parameters", {})
    if not isinstance(params_tbl, dict):
        raise ConfigError(f"{source}: parameters: expected a table, but got {show(params_tbl)}")
    params = tuple(_parameter(k, v, sw.sample, source) for k, v in params_tbl.items())
    if not (math.isnan(mt.soc_window_lo) or math.isnan(mt.soc_window_hi)) \
            and not mt.soc_window_lo < mt.soc_window_hi:
        raise ConfigError(f"{source}: metrics.soc_window_hi: expected a number > "
                          f"metrics.soc_window_lo ({mt.soc_window_lo}), "
                          f"but got {show(mt.soc_window_hi)}")
    if sw.base:
        path = Path(sw.base)
        if not path.is_absolute() and root is not None:
            path = Path(root) / path
        base = load_config(path)
    else:
        base = Config()
    spec = Spec(source, sw, mt, params, base)
    if sw.sample == "grid" and spec.size > sw.max_configurations:
        raise ConfigError(f"{source}: sweep.max_configurations: expected a grid of at most "
                          f"{sw.max_configurations} configurations, but got {spec.size}")
    return spec


def load_spec(path: str | os.PathLike) -> Spec:
    """Read and validate a sweep spec file."""
    source = str(path)
    data = read_toml(path)
    return spec_from_dict(data, source, root=Path(path).parent)
