"""The configuration: frozen, typed sections in SI units; keys carry their units.

Defaults are the paper's car (Seaman & McPhee 2010, model.md), so an empty file is the
paper's configuration. See configs/paper-2010.toml for every key with comments.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from bevhil.config.fields import boolean, choice, int_list, integer, nonneg, num, pos, string

INF = math.inf


@dataclass(frozen=True)
class Battery:
    cells_series: int = integer(74, lo=1, hi=1000, doc="cell groups in series (N_s)")
    cells_parallel: int = integer(8, lo=1, hi=1000, doc="cells in parallel per group (N_p)")
    cell_capacity_ah: float = pos(0.85, doc="cell capacity, Ah")
    initial_soc: float = num(0.8, lo=0.0, hi=1.0, doc="SOC at start, fraction")
    soc_min: float = num(0.0, lo=0.0, hi=1.0, doc="SOC guard: no discharge below")
    soc_max: float = num(1.0, lo=0.0, hi=1.0, doc="SOC guard: no charge above")
    cell_voltage_min_v: float = num(3.0, lo=2.0, hi=4.5, doc="cell discharge cut-off, V")
    cell_voltage_max_v: float = num(4.2, lo=3.0, hi=5.0, doc="cell charge limit, V")
    max_discharge_current_a: float = pos(200.0, allow_inf=True, doc="pack, A")
    max_charge_current_a: float = pos(100.0, allow_inf=True, doc="pack, A, magnitude")


@dataclass(frozen=True)
class Converter:
    loss_constant_w: float = nonneg(0.0, doc="a in a + b|I| + c I^2, W")
    loss_linear_w_per_a: float = nonneg(0.0, doc="b, W/A")
    loss_quadratic_w_per_a2: float = nonneg(0.0, doc="c, W/A^2")
    max_current_a: float = pos(400.0, allow_inf=True, doc="pack-side current rating, A")
    max_power_w: float = pos(60000.0, allow_inf=True, doc="pack-side power rating, W")


@dataclass(frozen=True)
class Motor:
    resistance_ohm: float = pos(0.0175)
    inductance_h: float = pos(13e-6)
    inertia_kg_m2: float = pos(0.0236)
    rated_speed_rpm: float = pos(3600.0)
    rated_voltage_v: float = pos(150.0)
    rated_current_a: float = pos(96.0)
    rated_power_w: float = pos(12560.0)
    peak_current_a: float = pos(192.0)
    peak_power_w: float = pos(25120.0)
    current_loop_time_constant_s: float = num(0.001, lo=1e-5, hi=0.1)
    speed_loop_kp_a_per_rad_s: float = nonneg(20.0)
    speed_loop_ki_a_per_rad: float = nonneg(100.0)


@dataclass(frozen=True)
class Vehicle:
    mass_kg: float = pos(1613.0)
    tire_radius_m: float = pos(0.3225)
    gear_ratio: float = pos(9.0)
    gravity_m_s2: float = pos(9.8)
    rolling_resistance: float = num(0.0, lo=0.0, hi=0.1)
    drag_area_m2: float = num(0.0, lo=0.0, hi=20.0)
    air_density_kg_m3: float = num(1.2, lo=0.0, hi=5.0)
    friction_brake: bool = boolean(False)
    max_brake_force_n: float = nonneg(0.0)
    sign_smoothing_speed_m_s: float = num(0.05, lo=1e-4, hi=1.0)


@dataclass(frozen=True)
class Limits:
    enabled: bool = boolean(False, doc="enforce pack, converter and motor rating limits")


@dataclass(frozen=True)
class Driver:
    kp_nm_per_m_s: float = nonneg(1000.0)
    ki_nm_per_m: float = nonneg(1500.0)
    kd_nm_s2_per_m: float = nonneg(0.0)
    max_torque_nm: float = pos(150.0)
    anti_windup_gain_per_s: float = nonneg(2.0)
    period_s: float = num(0.01, lo=1e-5, hi=1.0)


@dataclass(frozen=True)
class Terrain:
    grade_index: str = choice("time", ("time", "distance"))


@dataclass(frozen=True)
class Simulation:
    step_s: float = num(0.001, lo=1e-6, hi=0.1)
    substeps: int = integer(1, lo=1, hi=1000)


@dataclass(frozen=True)
class Bus:
    interface: str | None = string(None, doc="python-can interface (socketcan, virtual, ...)")
    channel: str | None = string(None, doc="python-can channel (can0, vcan0, ...)")
    bitrate: int = integer(500000, lo=10000, hi=1000000)
    dbc: str = string("dbc/bevhil.dbc", doc="DBC file, relative to the config's folder or cwd")
    mapping: str | None = string(None, doc="mapping TOML (docs/mapping.md); default: bevhil's "
                                 "own for bus.dbc. Its dbc key then names the DBC")


@dataclass(frozen=True)
class Loop:
    rate_hz: float = num(1000.0, lo=100.0, hi=10000.0)
    spin_s: float = num(0.0002, lo=0.0, hi=0.01, doc="busy-wait this long before a deadline")
    sched_fifo_priority: int = integer(0, lo=0, hi=99, doc="0 = normal scheduling")
    cpu_affinity: tuple[int, ...] = int_list((), doc="CPUs to pin the loop to; [] = any")
    lock_memory: bool = boolean(False)
    freeze_gc: bool = boolean(True)
    overrun_policy: str = choice("skip", ("skip", "catch-up"))
    command_timeout_s: float = num(0.1, lo=0.005, hi=10.0)
    command_torque_limit_nm: float = num(300.0, lo=1.0, hi=3000.0,
                                         doc="larger |TorqueRequest| is OutOfRange")
    command_speed_limit_rpm: float = num(12000.0, lo=1.0, hi=20000.0,
                                         doc="larger |SpeedRequest| is OutOfRange")
    recover_count: int = integer(3, lo=1, hi=100)
    status_window_s: float = num(0.1, lo=0.01, hi=10.0)
    max_rx_per_cycle: int = integer(64, lo=1, hi=10000, doc="frames drained per cycle, at most")
    python_can_path: str = choice("bridge", ("bridge", "inline"),
                                  doc="python-can buses: 'bridge' runs the compiled loop, "
                                  "frames moved by two threads (bevhil.canio.bridge); 'inline' "
                                  "runs the cycle in Python")


@dataclass(frozen=True)
class Recording:
    trace_rate_hz: float = num(100.0, lo=1.0, hi=5000.0)
    can_log: str = string("can.blf", doc="CAN log file name; its suffix picks the format")
    flush_interval_s: float = num(0.5, lo=0.05, hi=1.0)


@dataclass(frozen=True)
class Control:
    plant_control_enabled: bool = boolean(False, doc="accept PlantControl frames")


@dataclass(frozen=True)
class Faults:
    scenario: str | None = string(None, doc="TOML timeline of faults to inject, relative to "
                                  "the config's folder or cwd (docs/faults.md)")
    control_socket: str | None = string(None, doc="a Unix socket path: faults applied and "
                                        "cleared at run time (bevhil fault); unset: off")


@dataclass(frozen=True)
class PlantSource:
    fmu: str | None = string(None, doc="an FMI 2.0 co-simulation FMU to run instead of the "
                             "built-in plant, relative to the config's folder or cwd "
                             "(docs/fmi.md)")
    fmu_mapping: str | None = string(None, doc="TOML naming the FMU variables of the plant's "
                                     "inputs and outputs; default: by name (bevhil's FMU)")


SECTIONS: dict[str, type] = {
    "battery": Battery,
    "converter": Converter,
    "motor": Motor,
    "vehicle": Vehicle,
    "limits": Limits,
    "driver": Driver,
    "terrain": Terrain,
    "simulation": Simulation,
    "bus": Bus,
    "loop": Loop,
    "recording": Recording,
    "control": Control,
    "plant": PlantSource,
    "faults": Faults,
}


@dataclass(frozen=True)
class Config:
    """A validated bevhil configuration. ``source`` names the file it came from."""

    battery: Battery = Battery()
    converter: Converter = Converter()
    motor: Motor = Motor()
    vehicle: Vehicle = Vehicle()
    limits: Limits = Limits()
    driver: Driver = Driver()
    terrain: Terrain = Terrain()
    simulation: Simulation = Simulation()
    bus: Bus = Bus()
    loop: Loop = Loop()
    recording: Recording = Recording()
    control: Control = Control()
    plant: PlantSource = PlantSource()
    faults: Faults = Faults()
    source: str = "<defaults>"
