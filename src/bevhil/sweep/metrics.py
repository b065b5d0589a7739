"""Performance metrics of a configuration, by simulation (definitions in docs/sweep.md).

For each configuration:

- ``t_0_50_s``, ``t_0_100_s``: time from rest to 50 and 100 km/h on the flat at *full torque*:
  torque mode with a constant request of ``full_torque_nm``, every limit as configured.
  Full torque is the motor's maximum torque k * I_peak when ``[limits] enabled``; with limits
  off (the paper's ideal motor has no current limit) it is the driver's own bound
  ``driver.max_torque_nm``, the most the cycle driver would ever ask. Either can be set in
  the spec (``metrics.full_torque_nm``). The plant still clips the request to what the pack
  can deliver (its maximum-power point, always enforced). nan: not reached within
  ``accel_time_limit_s``.
- ``top_speed_kmh``: the speed at which the largest tractive force equals road resistance
  on the flat, i.e. the plant's own net acceleration at full torque, current loop settled,
  pack at the initial SOC with relaxed RC circuits, is zero (bisection). inf when the
  force exceeds resistance at every speed up to ``top_speed_cap_kmh``: a car with no drag
  and no rolling resistance (the paper's) has no such speed; the motor model has no speed
  limit either, so set ``max_motor_speed_rpm`` to cap it at a motor speed.
- ``gradeability_pct`` (and ``_deg``): the largest grade (100 tan alpha) at which
  ``grade_speed_kmh`` can be held at full torque (same steady state); nan if that speed
  cannot be held on the flat; capped at ``max_grade_pct``.
- on the drive cycle (PID driver as in ``bevhil simulate``): ``energy_wh_per_km`` (pack
  terminal energy, net of regeneration, per km driven), ``chem_wh_per_km`` (the chemical
  energy out of the cells' capacity circuit, integral of V_oc I: terminal + internal
  losses), ``soc_used`` (SOC at start - SOC at end), ``range_km`` = usable energy / chem
  energy per km, where usable energy = N_s N_p C_cell * integral of V_oc(SOC) dSOC over the
  SOC window [``soc_window_lo``, ``soc_window_hi``] (default: battery.soc_min/soc_max).
  ``cycle_max_speed_error_kmh`` tells whether the car could follow the cycle at all.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numba
import numpy as np

from bevhil.config.schema import Config
from bevhil.plant import indices as ix
from bevhil.plant.params import build_params, initial_state, substeps_for
from bevhil.sim.driver import D_PERIOD, driver_gains
from bevhil.sweep import batch as bk
from bevhil.sweep import lanes
from bevhil.sweep.cycles import Cycle, get_cycle

PLANTS = ("quasi-static", "full")


@dataclass(frozen=True)
class MetricOptions:
    """How metrics are computed; the spec's [metrics] table (units in the names)."""

    cycle: str = "hard"
    step_s: float = 0.01
    plant: str = "quasi-static"
    #: run_kernels' kernel: "lanes" (fast, within docs/sweep.md's tolerance), "lanes-exact"
    #: or "rows" (bit for bit the simulator)
    kernel: str = "lanes"
    accel_targets_kmh: tuple[float, ...] = (50.0, 100.0)
    accel_time_limit_s: float = 60.0
    grade_speed_kmh: float = 50.0
    full_torque_nm: float | None = None
    soc_window: tuple[float, float] | None = None
    top_speed_cap_kmh: float = 500.0
    max_grade_pct: float = 100.0
    max_motor_speed_rpm: float | None = None
    grade_index: str | None = None


def full_torque(cfg: Config, override: float | None = None) -> float:
    """Full-torque request, N*m: k * I_peak with limits on, else the driver's bound."""
    if override is not None:
        return float(override)
    if cfg.limits.enabled:
        p = build_params(cfg)
        return float(p[ix.P_K] * p[ix.P_IPEAK])
    return float(cfg.driver.max_torque_nm)


def voc_integral(lo: float, hi: float) -> float:
    """Integral of the cell's V_oc(SOC) dSOC from ``lo`` to ``hi``, V (closed form of the
    Chen & Rincon-Mora polynomial-exponential, model.md)."""
    def f(s: float) -> float:
        return (1.031 / 35.0 * math.exp(-35.0 * s) + 3.685 * s + 0.2156 / 2 * s**2
                - 0.1178 / 3 * s**3 + 0.3201 / 4 * s**4)
    return f(hi) - f(lo)


@dataclass
class BatchInputs:
    """Arrays for the batched kernels (one row per configuration) and the fixed settings."""

    X0: np.ndarray
    P: np.ndarray
    G: np.ndarray
    BLEND: np.ndarray
    NSUB: np.ndarray
    TORQUE: np.ndarray
    SOC_LO: np.ndarray
    SOC_HI: np.ndarray
    USABLE_J: np.ndarray
    cycle: Cycle
    h: float
    nsteps: int
    drv_every: int
    qs: bool
    targets: np.ndarray
    accel_steps: int
    v_grade: float
    v_cap: float
    alpha_max: float
    v_motor_cap: np.ndarray | None = field(default=None)

    @property
    def n(self) -> int:
        return int(self.P.shape[0])

    def rows(self, lo: int, hi: int) -> BatchInputs:
        """The same inputs for configurations lo..hi-1 (a chunk)."""
        return self.take(np.arange(lo, hi))

    def take(self, idx: np.ndarray) -> BatchInputs:
        """The same inputs for the configurations ``idx`` (row numbers), in that order."""
        kw = dict(self.__dict__)
        for k in ("X0", "P", "G", "BLEND", "NSUB", "TORQUE", "SOC_LO", "SOC_HI", "USABLE_J",
                  "v_motor_cap"):
            kw[k] = np.ascontiguousarray(kw[k][idx])
        return BatchInputs(**kw)


def prepare_batch(configs: list[Config], opt: MetricOptions = MetricOptions()) -> BatchInputs:
    """Kernel inputs for ``configs`` (validated Config objects)."""
    if not configs:
        raise ValueError("prepare_batch: expected at least one configuration, but got none")
    gi = opt.grade_index or configs[0].terrain.grade_index
    cyc = get_cycle(opt.cycle, gi)
    h = float(opt.step_s)
    qs = opt.plant == "quasi-static"
    n = len(configs)
    X0 = np.zeros((n, ix.NX))
    P = np.zeros((n, ix.NP))
    G = np.zeros((n, 6))
    BLEND = np.zeros(n)
    NSUB = np.zeros(n, dtype=np.int64)
    TORQUE = np.zeros(n)
    SOC_LO = np.zeros(n)
    SOC_HI = np.zeros(n)
    USABLE = np.zeros(n)
    VMC = np.full(n, np.inf)
    drv_every = None
    for i, cfg in enumerate(configs):
        X0[i] = initial_state(cfg)
        P[i] = build_params(cfg, grade_by_distance=cyc.grade_by_distance)
        de = max(1, int(round(cfg.driver.period_s / h)))
        if drv_every is None:
            drv_every = de
        elif de != drv_every:
            raise ValueError("prepare_batch: expected one driver period for all configurations, "
                             f"but got {configs[0].driver.period_s} and {cfg.driver.period_s}")
        G[i] = driver_gains(cfg)
        G[i, D_PERIOD] = de * h
        BLEND[i] = 1.0 if cfg.vehicle.friction_brake else 0.0
        NSUB[i] = cfg.simulation.substeps if qs else substeps_for(h, cfg)
        TORQUE[i] = full_torque(cfg, opt.full_torque_nm)
        lo, hi = opt.soc_window or (cfg.battery.soc_min, cfg.battery.soc_max)
        SOC_LO[i], SOC_HI[i] = lo, hi
        b = cfg.battery
        USABLE[i] = (b.cells_series * b.cells_parallel * 3600.0 * b.cell_capacity_ah
                     * voc_integral(lo, hi))
        if opt.max_motor_speed_rpm is not None:
            VMC[i] = opt.max_motor_speed_rpm * 2 * math.pi / 60 * (P[i, ix.P_RADIUS]
                                                                  / P[i, ix.P_GEAR])
    assert drv_every is not None  # set by the first of the configurations (checked non-empty)
    return BatchInputs(
        X0, P, G, BLEND, NSUB, TORQUE, SOC_LO, SOC_HI, USABLE, cyc, h,
        int(round(cyc.duration_s / h)), drv_every, qs,
        np.asarray(opt.accel_targets_kmh, dtype=float) / 3.6,
        int(math.ceil(opt.accel_time_limit_s / h)), opt.grade_speed_kmh / 3.6,
        opt.top_speed_cap_kmh / 3.6, math.atan(opt.max_grade_pct / 100.0), VMC)


KERNELS = ("lanes", "lanes-exact", "rows")

#: the fast tiles' results are redone by the exact ones (docs/sweep.md, "Tolerance") for a
#: configuration whose cycle ends early, whose SOC at the start or end of the cycle is below
#: EXACT_SOC_BELOW (the cell model is singular near empty: C_ts crosses 0 at SOC 0.005, R_tl
#: grows as exp(-155 SOC)), or within EXACT_SOC_MARGIN of one of its enabled SOC limits
#: (where the plant switches the current off): there the plant is ill-conditioned, an ulp
#: anywhere moves its results by percent
EXACT_SOC_BELOW = 0.05
EXACT_SOC_MARGIN = 0.01


def ill_conditioned(b: BatchInputs, cy: np.ndarray) -> np.ndarray:
    """Which rows of ``b`` the fast tiles' cycle outputs ``cy`` put where
    :data:`EXACT_SOC_BELOW` says the plant is ill-conditioned (bool per row)."""
    s0, s1 = cy[:, bk.CY_SOC0], cy[:, bk.CY_SOC1]
    lo, hi = np.minimum(s0, s1), np.maximum(s0, s1)
    lim = b.P[:, ix.P_LIMITS_ON] > 0.5
    bad = (cy[:, bk.CY_STEPS] < b.nsteps) | ~(lo >= EXACT_SOC_BELOW)  # NaN: bad
    bad |= lim & (lo < b.P[:, ix.P_SOC_MIN] + EXACT_SOC_MARGIN)
    bad |= lim & (hi > b.P[:, ix.P_SOC_MAX] - EXACT_SOC_MARGIN)
    return np.asarray(bad, dtype=bool)


def redo_width(n: int, threads: int) -> int:
    """Configurations per exact tile for ``n`` of them on ``threads`` threads: a whole tile
    (``lanes.W``) where there are enough to give every thread whole tiles, else fewer (a
    multiple of ``lanes.VEC``) so that every thread gets a share. An exact tile advances
    only its own lanes, so the redo of a few configurations after the fast pass costs
    their lanes spread over the threads instead of a whole tile on one thread."""
    share = -(-n // max(1, threads))
    return int(min(lanes.W, lanes.VEC * -(-share // lanes.VEC)))


def run_kernels(b: BatchInputs, parallel: bool = True,
                kernel: str = "lanes") -> dict[str, np.ndarray]:
    """Run every experiment for every row of ``b``; raw kernel outputs.

    ``kernel="lanes"`` (default): the structure-of-arrays tiles of :mod:`bevhil.sweep.lanes`
    for the cycle and the full-torque run, one call per substep count (the full plant's
    substeps follow tau_c), with reciprocals, a series tanh and fused multiply-adds: equal to
    ``"rows"`` (:mod:`bevhil.sweep.batch`, one configuration at a time, bit for bit the
    simulator) within docs/sweep.md's tolerance; configurations where the plant is
    ill-conditioned (:func:`ill_conditioned`) are redone by ``"lanes-exact"``: the same tiles
    with the plant's arithmetic, bit for bit ``"rows"``. Terrain indexed by distance always takes
    ``"rows"``."""
    if kernel not in KERNELS:
        raise ValueError(f"run_kernels: expected kernel one of {', '.join(KERNELS)}, "
                         f"but got {kernel!r}")
    n = b.n
    CY = np.zeros((n, bk.NCY))
    TA = np.zeros((n, b.targets.shape[0]))
    AC = np.zeros((n, bk.NAC))
    ST = np.zeros((n, bk.NST))
    if kernel == "rows" or not lanes.supported(b.cycle.grade_by_distance):
        fn = bk.metrics_parallel if parallel else bk.metrics_serial
        fn(b.X0, b.P, b.G, b.BLEND, b.NSUB, b.TORQUE, b.cycle.grade_x, b.cycle.grade_rad,
           b.cycle.t, b.cycle.v, b.h, b.nsteps, b.drv_every, b.qs, b.targets, b.accel_steps,
           b.v_grade, b.v_cap, b.alpha_max, CY, TA, AC, ST)
        return {"CY": CY, "TA": TA, "AC": AC, "ST": ST}
    cyx = lanes.cycle_parallel_exact if parallel else lanes.cycle_serial_exact
    acx = lanes.accel_parallel_exact if parallel else lanes.accel_serial_exact
    for nsub in np.unique(b.NSUB):
        rows = np.flatnonzero(b.NSUB == nsub)
        g = b if rows.size == n else b.take(rows)
        cy = np.zeros((g.n, bk.NCY))
        ta = np.zeros((g.n, b.targets.shape[0]))
        ac = np.zeros((g.n, bk.NAC))
        if kernel == "lanes":
            cyc = lanes.cycle_parallel if parallel else lanes.cycle_serial
            acc = lanes.accel_parallel if parallel else lanes.accel_serial
            cyc(g.X0, g.P, g.G, g.BLEND, int(nsub), g.cycle.grade_x, g.cycle.grade_rad,
                g.cycle.t, g.cycle.v, g.h, g.nsteps, g.drv_every, g.qs, cy)
            acc(g.X0, g.P, g.TORQUE, int(nsub), g.h, g.accel_steps, g.qs, g.targets, ta, ac)
            redo = np.flatnonzero(ill_conditioned(g, cy))
        else:
            redo = np.arange(g.n)
        if len(redo):
            e = g if len(redo) == g.n else g.take(redo)
            c2, t2, a2 = np.zeros((e.n, bk.NCY)), np.zeros_like(ta[redo]), np.zeros((e.n, bk.NAC))
            w = redo_width(e.n, numba.get_num_threads() if parallel else 1)
            cyx(e.X0, e.P, e.G, e.BLEND, int(nsub), e.cycle.grade_x, e.cycle.grade_rad,
                e.cycle.t, e.cycle.v, e.h, e.nsteps, e.drv_every, e.qs, c2, w)
            acx(e.X0, e.P, e.TORQUE, int(nsub), e.h, e.accel_steps, e.qs, e.targets, t2, a2, w)
            cy[redo], ta[redo], ac[redo] = c2, t2, a2
        CY[rows], TA[rows], AC[rows] = cy, ta, ac
    st = bk.steady_parallel if parallel else bk.steady_serial
    st(b.X0, b.P, b.TORQUE, b.v_grade, b.v_cap, b.alpha_max, ST)
    return {"CY": CY, "TA": TA, "AC": AC, "ST": ST}


def derive(b: BatchInputs, raw: dict[str, np.ndarray],
           opt: MetricOptions = MetricOptions()) -> dict[str, np.ndarray]:
    """Metric columns (name -> array, one entry per configuration) from kernel outputs."""
    CY, TA, AC, ST = raw["CY"], raw["TA"], raw["AC"], raw["ST"]
    out: dict[str, np.ndarray] = {}
    for k, v in enumerate(opt.accel_targets_kmh):
        out[f"t_0_{v:g}_s"] = TA[:, k]
    out["full_torque_nm"] = b.TORQUE.copy()
    # cost proxies and the plot's labels, from the parameters the plant ran with
    out["gear_ratio"] = b.P[:, ix.P_GEAR].copy()
    out["pack_cells"] = (b.P[:, ix.P_NS] * b.P[:, ix.P_NP]).astype(np.int64)
    out["motor_peak_power_kw"] = b.P[:, ix.P_PPEAK] / 1e3
    out["motor_peak_torque_nm"] = b.P[:, ix.P_K] * b.P[:, ix.P_IPEAK]
    assert b.v_motor_cap is not None  # prepare_batch sets it
    top = np.minimum(ST[:, bk.ST_TOP], b.v_motor_cap)
    out["top_speed_kmh"] = top * 3.6
    alpha = ST[:, bk.ST_GRADE]
    out["gradeability_pct"] = 100.0 * np.tan(alpha)
    out["gradeability_deg"] = np.degrees(alpha)
    dist_km = CY[:, bk.CY_DIST] / 1000.0
    with np.errstate(divide="ignore", invalid="ignore"):
        e_km = CY[:, bk.CY_E_PACK] / 3600.0 / dist_km
        c_km = CY[:, bk.CY_E_CHEM] / 3600.0 / dist_km
        rng = np.where(c_km > 0, b.USABLE_J / 3600.0 / c_km, np.inf)
    out["cycle_distance_km"] = dist_km
    out["energy_wh_per_km"] = e_km
    out["chem_wh_per_km"] = c_km
    out["soc_used"] = CY[:, bk.CY_SOC0] - CY[:, bk.CY_SOC1]
    out["soc_window_lo"] = b.SOC_LO.copy()
    out["soc_window_hi"] = b.SOC_HI.copy()
    out["usable_energy_kwh"] = b.USABLE_J / 3.6e6
    out["range_km"] = rng
    out["cycle_max_speed_error_kmh"] = CY[:, bk.CY_MAX_ERR] * 3.6
    out["cycle_completed"] = CY[:, bk.CY_STEPS] == b.nsteps
    out["accel_v_end_kmh"] = AC[:, bk.AC_V_END] * 3.6
    return out


def evaluate(configs: list[Config], opt: MetricOptions = MetricOptions(),
             parallel: bool = True) -> dict[str, np.ndarray]:
    """Metric columns for a list of configurations in one batched call."""
    b = prepare_batch(configs, opt)
    return derive(b, run_kernels(b, parallel, opt.kernel), opt)


def metrics_for(cfg: Config, opt: MetricOptions = MetricOptions()) -> dict[str, float]:
    """Metrics of one configuration as a dict of floats (bools for the flags)."""
    cols = evaluate([cfg], opt, parallel=False)
    return {k: (bool(v[0]) if v.dtype == bool else float(v[0])) for k, v in cols.items()}
