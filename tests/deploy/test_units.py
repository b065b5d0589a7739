"""Static checks of the systemd unit and networkd files.

What is verified here: ``systemd-analyze verify`` loads bevhil@.service (as the
instance bevhil@bench.service, with the example can0 drop-in) without errors
or warnings -- unknown keys, unparsable values, bad specifiers, missing
executables, missing dependency units; the hardening exposure score from
``systemd-analyze security --offline``; that the networkd keys exist in the
installed systemd.network(5)/systemd.netdev(5) of this systemd.

What is NOT verified (systemd is not PID 1 in the test container): that the
service starts, that SCHED_FIFO/CPUAffinity/limits are applied, that the
sandbox still lets bevhil open a CAN socket, that systemd-networkd accepts the
.network/.netdev files and sets the bitrate, or that the watchdog fires.
See docs/deployment.md for the checks to run on a real bench.
"""

from __future__ import annotations

import gzip
import re
import shutil
import subprocess
from pathlib import Path

import pytest

import bevhil

REPO = Path(bevhil.__file__).resolve().parents[2]
SYSTEMD = REPO / "systemd"
UNIT = SYSTEMD / "bevhil@.service"
DROPIN = SYSTEMD / "bevhil@bench.service.d" / "can0.conf"
BINARY = "/usr/local/bin/bevhil"

needs_analyze = pytest.mark.skipif(
    shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed (apt install systemd)"
)


def parse_unit(text: str) -> list[tuple[str, str, str]]:
    """(section, key, value) for every assignment, in order (keys may repeat)."""
    out, section = [], None
    for line in text.splitlines():
        s = line.strip()
        if not s or s[0] in "#;":
            continue
        if s.startswith("["):
            section = s.strip("[]")
            continue
        key, sep, value = s.partition("=")
        assert sep, f"unit line: expected KEY=VALUE, but got {line!r}"
        out.append((section, key.strip(), value.strip()))
    return out


def values(entries, section, key):
    return [v for s, k, v in entries if s == section and k == key]


def stub_copy(tmp_path: Path, binary: str = BINARY, target: Path | None = None) -> Path:
    """Copy the unit and drop-in into tmp_path with ExecStart's binary replaced by a stub.

    systemd-analyze verify checks that each Exec*= command is an executable;
    the stub stands in for /usr/local/bin/bevhil. Only the path changes.
    """
    if target is None:
        target = tmp_path / "bin" / "bevhil"
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_text("#!/bin/sh\nexit 0\n")
        target.chmod(0o755)
    units = tmp_path / "units"
    (units / "bevhil@bench.service.d").mkdir(parents=True)
    lines = UNIT.read_text().splitlines(keepends=True)
    exec_lines = [i for i, ln in enumerate(lines) if ln.startswith("Exec")]
    assert len(exec_lines) == 2  # ExecStartPre and ExecStart
    for i in exec_lines:
        assert lines[i].split("=", 1)[1].startswith(binary + " ")
        lines[i] = lines[i].replace(binary, str(target), 1)
    (units / "bevhil@.service").write_text("".join(lines))
    shutil.copy(DROPIN, units / "bevhil@bench.service.d" / "can0.conf")
    return units


def verify(path: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        ["systemd-analyze", "verify", "--man=no", str(path)],
        capture_output=True,
        text=True,
        cwd=path.parent,
        timeout=60,
    )


def problems(proc: subprocess.CompletedProcess) -> list[str]:
    return [ln for ln in (proc.stdout + proc.stderr).splitlines() if ln.strip()]


# ---- systemd-analyze -----------------------------------------------------------


@needs_analyze
def test_systemd_analyze_verify_passes(tmp_path):
    units = stub_copy(tmp_path)
    proc = verify(units / "bevhil@bench.service")
    assert proc.returncode == 0, proc.stderr
    assert problems(proc) == []


@needs_analyze
def test_verify_catches_mistakes_so_the_pass_means_something(tmp_path):
    # Control: the same call reports a typo in the drop-in and a missing binary.
    units = stub_copy(tmp_path)
    with open(units / "bevhil@bench.service.d" / "can0.conf", "a") as fh:
        fh.write("\n[Service]\nCPUSchedulingPolicy=fifx\nWatchdogSecs=3\n")
    out = "\n".join(problems(verify(units / "bevhil@bench.service")))
    assert "Failed to parse CPU scheduling policy" in out
    assert "Unknown key 'WatchdogSecs'" in out

    missing = stub_copy(tmp_path / "m", target=tmp_path / "m" / "no-such-bevhil")
    proc = verify(missing / "bevhil@bench.service")
    assert proc.returncode != 0
    assert "is not executable" in proc.stderr


@needs_analyze
def test_security_exposure_is_low(tmp_path):
    units = stub_copy(tmp_path)
    proc = subprocess.run(
        ["systemd-analyze", "security", "--offline=yes", "--no-pager", str(units / "bevhil@bench.service")],
        capture_output=True,
        text=True,
        cwd=units,
        timeout=60,
    )
    m = re.search(r"Overall exposure level for bevhil@bench\.service: ([0-9.]+)", proc.stdout)
    if proc.returncode not in (0, 1) or m is None:
        pytest.skip(f"systemd-analyze security --offline unsupported here: {proc.stderr.strip()[:200]}")
    assert float(m.group(1)) <= 2.5, proc.stdout


# ---- the unit's content ---------------------------------------------------------


def test_unit_key_settings():
    e = parse_unit(UNIT.read_text())
    svc = lambda key: values(e, "Service", key)  # noqa: E731
    assert svc("Type") == ["notify"]
    assert svc("NotifyAccess") == ["main"]
    assert svc("ExecStartPre") == [f"{BINARY} check-config /etc/bevhil/%i.toml"]
    # a new run folder per start under the state directory: a restart never overwrites
    assert svc("ExecStart") == [
        f"{BINARY} run --config /etc/bevhil/%i.toml --record-in %S/bevhil/%i $BEVHIL_RUN_ARGS"
    ]
    assert svc("StateDirectory") == ["bevhil/%i"]
    assert svc("Restart") == ["on-failure"]
    assert svc("KillSignal") == ["SIGTERM"]
    assert svc("CPUSchedulingPolicy") == ["fifo"]
    assert svc("ProtectSystem") == ["strict"]
    assert svc("NoNewPrivileges") == ["yes"]
    assert svc("PrivateTmp") == ["yes"]
    assert svc("ProtectHome") == ["yes"]
    assert set(svc("RestrictAddressFamilies")[0].split()) == {"AF_CAN", "AF_UNIX", "AF_NETLINK"}
    # the start timeout leaves room for a numba compile; the watchdog is far above a cycle
    assert int(svc("TimeoutStartSec")[0]) >= 120
    assert svc("WatchdogSec") == ["5s"]
    # settings that would break a real-time, JIT-compiling CAN service must stay out
    keys = {k for s, k, _ in e}
    assert not keys & {"RestrictRealtime", "MemoryDenyWriteExecute", "PrivateNetwork", "DynamicUser"}


def test_kill_mode_lets_the_writer_finish_its_files():
    """Issue 15: with KillMode=mixed systemd SIGKILLed the recorder's writer as soon as the
    main process was gone. control-group sends SIGTERM to every process (the writer ignores
    it and drains) and SIGKILL only after TimeoutStopSec, which is above the recorder's own
    drain deadline."""
    from bevhil.rt.recorder import Recorder

    e = parse_unit(UNIT.read_text())
    svc = lambda key: values(e, "Service", key)  # noqa: E731
    assert svc("KillMode") == ["control-group"]
    assert svc("KillSignal") == ["SIGTERM"]
    assert not svc("SendSIGKILL") or svc("SendSIGKILL") == ["yes"]
    stop_s = int(svc("TimeoutStopSec")[0])
    assert stop_s >= Recorder(Path("/nonexistent")).stop_timeout_s + 5


def test_each_realtime_setting_has_a_comment():
    lines = UNIT.read_text().splitlines()
    for key in ("CPUSchedulingPolicy", "CPUSchedulingPriority", "CPUAffinity", "LimitRTPRIO", "LimitMEMLOCK"):
        (i,) = [n for n, ln in enumerate(lines) if ln.startswith(f"{key}=")]
        assert lines[i - 1].startswith("#"), f"{key}: expected a comment line above, but got {lines[i - 1]!r}"


def test_realtime_limits_cover_the_priority():
    e = parse_unit(UNIT.read_text())
    prio = int(values(e, "Service", "CPUSchedulingPriority")[0])
    assert 1 <= prio <= 99
    assert int(values(e, "Service", "LimitRTPRIO")[0]) >= prio
    assert values(e, "Service", "LimitMEMLOCK") == ["infinity"]


def test_dropin_binds_to_can0():
    e = parse_unit(DROPIN.read_text())
    assert values(e, "Unit", "BindsTo") == ["sys-subsystem-net-devices-can0.device"]
    assert "sys-subsystem-net-devices-can0.device" in values(e, "Unit", "After")
    assert "systemd-networkd-wait-online@can0.service" in values(e, "Unit", "Wants")
    assert values(e, "Service", "Environment") == ['BEVHIL_RUN_ARGS="--interface socketcan --channel can0"']


def test_the_checkouts_systemd_folder_is_the_package_data():
    """One copy: systemd/ in the checkout links to the package data the wheel ships."""
    data = Path(bevhil.__file__).resolve().parent / "data" / "systemd"
    assert SYSTEMD.is_symlink() and SYSTEMD.resolve() == data.resolve()
    assert sorted(p.name for p in SYSTEMD.rglob("*.service")) == ["bevhil@.service"]


# ---- networkd files against this systemd's manual ----------------------------------


def _documented_keys(manpage: str) -> dict[str, set[str]]:
    """Section name -> documented keys, read from an installed systemd man page."""
    for base in (Path("/usr/share/man/man5"),):
        path = base / f"{manpage}.5.gz"
        if path.exists():
            break
    else:
        pytest.skip(f"{manpage}(5) man page not installed")
    text = gzip.decompress(path.read_bytes()).decode("utf-8", "replace")
    text = re.sub(r"\\f[BIRP]", "", text).replace("\\&", "").replace("\\-", "-")
    keys: dict[str, set[str]] = {}
    section = None
    for line in text.splitlines():
        m = re.match(r'\.SH "\[(\w+)\] SECTION OPTIONS"', line, re.IGNORECASE)
        if m:
            section = m.group(1).lower()
            continue
        if line.startswith(".SH"):
            section = None
            continue
        if section and re.fullmatch(r"[A-Z][A-Za-z0-9]*=(, [A-Z][A-Za-z0-9]*=)*", line.strip()):
            keys.setdefault(section, set()).update(k.strip().rstrip("=") for k in line.split(","))
    return keys


@pytest.mark.parametrize(
    ("name", "manpage"),
    [("80-can0.network", "systemd.network"), ("80-vcan0.network", "systemd.network"),
     ("80-vcan0.netdev", "systemd.netdev")],
)
def test_networkd_keys_are_documented_for_this_systemd(name, manpage):
    documented = _documented_keys(manpage)
    for section, key, _value in parse_unit((SYSTEMD / "network" / name).read_text()):
        if section == "Match":
            continue  # [Match] keys are documented in prose form; Name= is universal
        assert key in documented.get(section.lower(), set()), f"{name}: [{section}] {key}= not in {manpage}(5)"


def test_can0_network_bitrate_and_restart():
    e = parse_unit((SYSTEMD / "network" / "80-can0.network").read_text())
    assert values(e, "Match", "Name") == ["can0"]
    assert values(e, "CAN", "BitRate") == ["500000"]
    assert values(e, "CAN", "RestartSec") == ["100ms"]
    n = parse_unit((SYSTEMD / "network" / "80-vcan0.netdev").read_text())
    assert values(n, "NetDev", "Kind") == ["vcan"] and values(n, "NetDev", "Name") == ["vcan0"]


@needs_analyze
def test_restartsec_is_a_valid_timespan():
    proc = subprocess.run(["systemd-analyze", "timespan", "100ms"], capture_output=True, text=True, timeout=30)
    assert proc.returncode == 0 and "100ms" in proc.stdout
