"""Issue 22, part 2: never a traceback, the same strictness everywhere.

One test per item: the exit status and the exact one line on stderr (``error: <thing>:
expected X, but got Y``), checked before any work is done. ``bevhil run``'s items are at
the end. (The bus flags, --duration and --rate-hz of every bus-facing command:
test_conventions_2.py.)
"""

from __future__ import annotations

import errno
import os
import socket
import subprocess
import sys
import uuid
from pathlib import Path

import pytest

from bevhil.cli import install_systemd as inst
from bevhil.cli import main, state_name

REPO = Path(__file__).resolve().parents[2]
SECTIONS = ("battery, converter, motor, vehicle, limits, driver, terrain, simulation, bus, "
            "loop, recording, control, plant, faults")


def cli(capsys, *argv) -> tuple[int, str, str]:
    rc = main([str(a) for a in argv])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def one_line(capsys, *argv) -> str:
    """Run; assert exit 2, nothing on stdout, one line on stderr; return it."""
    rc, out, err = cli(capsys, *argv)
    assert rc == 2, (argv, out, err)
    assert out == "" and err.endswith("\n") and err.count("\n") == 1, err
    assert "Traceback" not in err
    return err.rstrip("\n")


@pytest.fixture
def no_simulation(monkeypatch):
    """Every argument error must come before the first simulation."""
    from bevhil.sim import offline

    def fail(*a, **k):
        raise AssertionError("simulate() ran before the arguments were checked")

    monkeypatch.setattr(offline, "simulate", fail)


# --------------------------------------------------------------------------- tracebacks


def test_simulate_out_in_a_folder_that_cannot_exist(capsys, no_simulation):
    assert one_line(capsys, "simulate", "--out", "/proc/nope/a.csv") == (
        "error: --out /proc/nope/a.csv: expected a writable file path, but got No such file "
        "or directory")


def test_simulate_out_is_a_folder(capsys, tmp_path, no_simulation):
    assert one_line(capsys, "simulate", "--out", tmp_path) == (
        f"error: --out {tmp_path}: expected a writable file path, but got a directory")


def test_simulate_plot_with_an_unknown_format_fails_before_simulating(capsys, tmp_path,
                                                                       no_simulation):
    line = one_line(capsys, "simulate", "--out", tmp_path / "t.csv", "--plot", "f.xyz")
    assert line.startswith("error: --plot f.xyz: expected a file ending in .png, ")
    assert line.endswith(", but got '.xyz'") and ".pdf" in line and ".svg" in line


@pytest.mark.parametrize("interface, example", [("socketcan", "e.g. vcan0 or can0; "),
                                                ("pcan", "e.g. PCAN_USBBUS1; "),
                                                ("slcan", "")])
def test_demo_without_channel(capsys, monkeypatch, interface, example):
    monkeypatch.delenv("CAN_CHANNEL", raising=False)
    assert one_line(capsys, "demo", "--interface", interface) == (
        f"error: --channel: expected a channel for --interface {interface} ({example}or "
        f"$CAN_CHANNEL), but got none")


def test_demo_unknown_interface(capsys):
    line = one_line(capsys, "demo", "--interface", "nope", "--channel", "x")
    assert line.startswith("error: --interface: expected pair or a python-can interface (")
    assert "socketcan" in line and "virtual" in line and line.endswith(", but got 'nope'")


def test_run_demo_api_without_channel_is_a_bevhil_error():
    from bevhil.demorun import run_demo
    from bevhil.errors import ConfigError

    with pytest.raises(ConfigError, match=r"^channel: expected a channel \(e.g. vcan0\) with "
                                          r"interface pcan, but got none$"):
        run_demo(interface="pcan", channel=None)


# --------------------------------------------------------------------------- accepted silently


@pytest.mark.parametrize("value", ["-1", "0", "nan"])
def test_demo_duration(capsys, value):
    what = "a finite number" if value == "nan" else "a number"  # as run and ecu say it
    assert one_line(capsys, "demo", "--duration", value) == (
        f"error: --duration: expected {what} > 0 (s), but got {float(value):g}")


@pytest.mark.parametrize("flag", ["--step-ms", "--record-ms", "--driver-ms"])
def test_simulate_zero_periods(capsys, tmp_path, no_simulation, flag):
    assert one_line(capsys, "simulate", "--out", tmp_path / "t.csv", flag, "0") == (
        f"error: {flag}: expected a number > 0 (ms), but got 0")


def test_simulate_step_above_the_maximum(capsys, tmp_path, no_simulation):
    assert one_line(capsys, "simulate", "--out", tmp_path / "t.csv", "--step-ms", "200") == (
        "error: --step-ms: expected a step <= 100 ms, but got 200 ms")


def test_simulate_step_must_divide_the_driver_period(capsys, tmp_path, no_simulation):
    """The driver (PID) period used to be rounded silently to whole steps (--step-ms 200
    ran the driver every 200 ms: final SOC 72.16 % instead of 75.26 %)."""
    assert one_line(capsys, "simulate", "--out", tmp_path / "t.csv", "--step-ms", "3") == (
        "error: --step-ms: expected a step that divides the driver period (10 ms, "
        "driver.period_s of <defaults>) into whole steps, but got 3 ms (3.33 steps)")
    assert one_line(capsys, "simulate", "--out", tmp_path / "t.csv", "--step-ms", "2",
                    "--record-ms", "5") == (
        "error: --record-ms: expected a whole number of steps of 2 ms, but got 5 ms "
        "(2.5 steps)")


def test_simulate_api_step_checks():
    import bevhil
    from bevhil.errors import ConfigError

    for kw, msg in [
        ({"step_s": 0}, "step_s: expected a number > 0 (s), but got 0"),
        ({"step_s": 0.2}, "step_s: expected a step <= 0.1 s, but got 0.2 s"),
        ({"driver_period_s": 0.0155}, "driver_period_s: expected a whole number of steps of "
                                      "0.001 s (simulation.step_s of <defaults>), but got "
                                      "0.0155 s (15.5 steps)"),
    ]:
        with pytest.raises(ConfigError) as exc:
            bevhil.simulate(None, "hill-up", **kw)
        assert str(exc.value) == msg


def test_simulate_step_zero_is_not_the_default_step(tmp_path):
    """--step-ms 0 used to run silently with the 1 ms default (``0 or default``)."""
    r = subprocess.run([sys.executable, "-m", "bevhil", "simulate", "--step-ms", "0",
                        "--out", str(tmp_path / "t.csv")], capture_output=True, text=True,
                       timeout=120)
    assert (r.returncode, r.stdout) == (2, "")
    assert r.stderr == "error: --step-ms: expected a number > 0 (ms), but got 0\n"
    assert not (tmp_path / "t.csv").exists()


def test_report_dbc_that_does_not_exist(capsys, tmp_path):
    assert one_line(capsys, "report", tmp_path, "--dbc", "nothere.dbc") == (
        "error: --dbc nothere.dbc: expected an existing DBC file, but got no such file")
    assert one_line(capsys, "report", tmp_path, "--dbc", tmp_path) == (
        f"error: --dbc {tmp_path}: expected an existing DBC file, but got a directory")


def test_jitter_dbc_and_json_checked_before_reading(capsys, tmp_path):
    cap = tmp_path / "c.log"
    cap.write_text("(1700000000.000000) can0 123#00\n")
    assert one_line(capsys, "jitter", cap, "--dbc", "nothere.dbc") == (
        "error: --dbc nothere.dbc: expected an existing DBC file, but got no such file")
    assert one_line(capsys, "jitter", cap, "--json", "/proc/nope/r.json") == (
        "error: --json /proc/nope/r.json: expected a writable file path, but got No such "
        "file or directory")


def fake_sys_net(root: Path, **types: int) -> Path:
    for name, kind in types.items():
        (root / name).mkdir(parents=True)
        (root / name / "type").write_text(f"{kind}\n")
    return root


@pytest.mark.parametrize("interface, line", [
    ("eth0", "error: --interface: expected a CAN interface such as can0 or vcan0, but got "
             "'eth0', an Ethernet interface"),
    ("lo", "error: --interface: expected a CAN interface such as can0 or vcan0, but got "
           "'lo', the loopback interface"),
    ("wlan0", "error: --interface: expected a CAN interface such as can0 or vcan0 (or an "
              "existing interface of type CAN), but got 'wlan0'"),
])
def test_install_systemd_interface_must_be_can(capsys, tmp_path, monkeypatch, interface, line):
    monkeypatch.setattr(inst, "SYS_NET", fake_sys_net(tmp_path / "net", eth0=1, lo=772,
                                                      mycan=280))
    prefix = tmp_path / "root"
    assert one_line(capsys, "install-systemd", "--prefix", prefix, "--venv", sys.prefix,
                    "--interface", interface, "--dry-run") == line
    assert not prefix.exists()


def test_install_systemd_accepts_can_interfaces(tmp_path, monkeypatch):
    monkeypatch.setattr(inst, "SYS_NET", fake_sys_net(tmp_path / "net", mycan=280, eth0=1))
    for name in ("mycan", "can0", "vcan3", "slcan0"):  # of type CAN, or not there yet
        inst.check_can_interface(name)


@pytest.mark.parametrize("text, got", [("", "an empty file"),
                                       ("# only a comment\n", "no section (only comments)")])
@pytest.mark.parametrize("command", ["check-config", "simulate", "demo"])
def test_empty_config_file(capsys, tmp_path, no_simulation, text, got, command):
    cfg = tmp_path / "empty.toml"
    cfg.write_text(text)
    argv = [cfg] if command == "check-config" else ["--config", cfg]
    if command == "simulate":
        argv += ["--out", tmp_path / "t.csv"]
    assert one_line(capsys, command, *argv) == (
        f"error: {cfg}: expected a configuration with at least one section ({SECTIONS}), "
        f"but got {got}")


# --------------------------------------------------------------------------- names and advice


def bad_dbc_config(tmp_path: Path) -> tuple[Path, Path]:
    dbc = tmp_path / "bad.dbc"
    dbc.write_text("BO_ what\n")
    cfg = tmp_path / "c.toml"
    cfg.write_text('[bus]\ndbc = "bad.dbc"\n')
    return cfg, dbc


@pytest.mark.parametrize("command", ["check-config", "demo"])
def test_dbc_error_in_a_config_names_the_config(capsys, tmp_path, command):
    cfg, dbc = bad_dbc_config(tmp_path)
    argv = [cfg] if command == "check-config" else ["--config", cfg]
    line = one_line(capsys, command, *argv)
    assert line.startswith(f"error: {dbc}: expected a valid DBC file, but got ")
    assert line.endswith(f" (bus.dbc of {cfg})")
    m = tmp_path / "m.toml"
    m.write_text('[bus]\ndbc = "missing.dbc"\n')
    line = one_line(capsys, command, *([m] if command == "check-config" else ["--config", m]))
    assert line.startswith("error: bus.dbc: expected an existing DBC file, but 'missing.dbc' "
                           "is not in ")
    assert line.endswith(f" (in {m})")


def test_demo_socketcan_without_can_in_the_kernel_says_what_to_do(capsys, monkeypatch):
    real = socket.socket

    def no_can(family=-1, *a, **k):
        if family == getattr(socket, "AF_CAN", object()):
            raise OSError(errno.EAFNOSUPPORT, "Address family not supported by protocol")
        return real(family, *a, **k)

    monkeypatch.setattr(socket, "socket", no_can)
    assert one_line(capsys, "demo", "--interface", "socketcan", "--channel", "vcan0") == (
        "error: --interface socketcan: expected a kernel with SocketCAN, but got no CAN in "
        "this kernel; run it under `bevhil vcan-run -- bevhil demo --interface socketcan "
        "--channel vcan0`, or use --interface virtual")


@pytest.mark.skipif(not hasattr(socket, "AF_CAN"), reason="no AF_CAN in this Python")
def test_demo_socketcan_channel_that_does_not_exist(capsys):
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except OSError:
        pytest.skip("this kernel has no CAN")
    name = "vcan" + uuid.uuid4().hex[:6]
    line = one_line(capsys, "demo", "--interface", "socketcan", "--channel", name)
    assert line.startswith(f"error: --channel {name}: expected an existing CAN interface, "
                           f"but got no such interface; create it (ip link add dev {name} "
                           f"type vcan; ip link set up {name}) or run it under ")


def test_sweep_workers_and_out(capsys, tmp_path):
    spec = REPO / "configs" / "sweep-example.toml"
    assert one_line(capsys, "sweep", spec, "--workers", "0") == (
        "error: --workers: expected a number of worker processes >= 1, but got 0")
    f = tmp_path / "f.csv"
    f.write_text("")
    assert one_line(capsys, "sweep", spec, "--out", f) == (
        f"error: --out {f}: expected an output folder, but got a file")


def test_state_names_are_spelt_as_in_the_dbc():
    assert [state_name(n) for n in ("INIT", "READY", "RUNNING", "SAFE_STATE", "FAULT")] == \
        ["Init", "Ready", "Running", "SafeState", "Fault"]


# --------------------------------------------------------------------------- bevhil run
# --duration, --rate-hz, --fifo and --cpu, checked in src/bevhil/cli/run.py before anything
# starts.

RUN = ["run", "--interface", "virtual", "--channel", "errors-test", "--no-record"]


def test_run_fifo_out_of_range(capsys):
    assert one_line(capsys, *RUN, "--duration", "0.1", "--fifo", "120") == (
        "error: --fifo: expected a SCHED_FIFO priority from 1 to 99 (0: normal scheduling), "
        "but got 120")


def test_run_cpu_not_available(capsys):
    cpus = sorted(os.sched_getaffinity(0))
    bad = max(cpus) + 5
    assert one_line(capsys, *RUN, "--duration", "0.1", "--cpu", str(bad)) == (
        f"error: --cpu {bad}: expected a CPU this process may run on "
        f"({', '.join(map(str, cpus))}), but got {bad}")


def test_run_negative_duration(capsys):
    assert one_line(capsys, *RUN, "--duration", "-1") == (
        "error: --duration: expected a number > 0 (s), but got -1")


def test_run_rate_hz_5000_runs(capsys):
    """5 kHz, the documented maximum, used to fail on loop.spin_s, a key never set."""
    rc, out, err = cli(capsys, *RUN, "--duration", "0.1", "--rate-hz", "5000")
    assert rc == 0 and "spin_s" not in err, err
