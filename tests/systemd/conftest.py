"""The systemd test group: one boot of a user-mode Linux guest with systemd as PID 1.

The session fixture :func:`bench` builds (once, cached) a Debian 12 root with
:mod:`bevhil.vcan.sdroot`, boots it once with :mod:`bevhil.vcan.sdguest`, and runs
``guest_checks.py`` there as a job: bevhil installed the README's way, then
``bevhil@bench`` started, watched, stalled, restarted and stopped through systemd. The
tests assert on what the guest wrote (systemd's properties and journal, ``/proc``, the
run folders and a candump log), read here on the host.

Where the group cannot run here (not root, no debootstrap, no overlay mount, the archive
unreachable, no user-mode Linux) every test is skipped with the reason, and fails under
CI=true. ``BEVHIL_KEEP_GUEST=1`` keeps the guest's folders (path in the log).
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import struct
import tempfile
from pathlib import Path

import pytest
from crccheck.crc import Crc8SaeJ1850

from bevhil import _jit
from bevhil.vcan import provision, runner, sdguest, sdroot

ROOT = Path(__file__).resolve().parents[2]
GUEST_CHECKS = Path(__file__).with_name("guest_checks.py")
#: MotorCommands canplayer replays: torque request, how many, how far apart (s): 3 s of
#: commands, so the plant runs through three or more STATUS= lines (one a second)
TORQUE_NM = 100.0
N_FRAMES = 300
FRAME_PERIOD_S = 0.010
#: Boot, warm start, watchdog (5 s), RestartSec (5 s), a second start and the stop take
#: about a minute; a cold numba cache adds one more inside UML.
GUEST_TIMEOUT_S = 600.0
#: Where the unit's user writes (sdguest.boot: hostfs would make its files root's).
TMPFS = ("/tmp", "/var/tmp", "/var/lib/bevhil", "/var/cache/bevhil")


def _skip_or_fail(reason: str) -> None:
    if os.environ.get("CI", "").strip().lower() in ("1", "true", "yes"):
        pytest.fail(f"{reason}; CI=true, so this is a failure, not a skip", pytrace=False)
    pytest.skip(reason)


def motor_command(torque_nm: float, counter: int) -> bytes:
    """MotorCommand by the byte table of docs/can-interface.md: torque mode, enabled."""
    head = struct.pack("<hhBBB", round(torque_nm / 0.1), 0, 1 | 1 << 4, 0, counter & 0x0F)
    return head + bytes([Crc8SaeJ1850.calc(head)])


def ecu_log() -> list[str]:
    """The ECU's MotorCommands as a candump -L log (what canplayer replays), 10 ms apart."""
    return [f"({k * FRAME_PERIOD_S:.6f}) vcan0 100#{motor_command(TORQUE_NM, k).hex().upper()}"
            for k in range(N_FRAMES)]


@dataclasses.dataclass
class Bench:
    """What the guest left: its results, its files (by guest path) and the boot's figures."""

    results: dict
    upper: Path
    job: Path
    figures: dict

    def guest_path(self, path: str) -> Path:
        """A guest file after the boot; /var/lib/bevhil was a tmpfs, copied to the job."""
        if path.startswith("/var/lib/bevhil"):
            return self.job / "var-lib-bevhil" / path[len("/var/lib/bevhil"):].lstrip("/")
        return self.upper / path.lstrip("/")

    def journal(self) -> list[dict]:
        return [json.loads(line) for line in self.results["journal"].splitlines() if line]

    def messages(self) -> list[str]:
        return [str(e.get("MESSAGE", "")) for e in self.journal()]


def _seed_numba_cache(job: Path) -> bool:
    """The kernels the host suite compiled, for the unit's cache (same sources, same paths:
    the checkout is mounted at its own path); False if there are none."""
    if not _jit.CACHE_DIR.is_dir() or not any(_jit.CACHE_DIR.rglob("*.nbi")):
        return False
    shutil.copytree(_jit.CACHE_DIR, job / "numba-seed")
    return True


@pytest.fixture(scope="session")
def bench(tmp_path_factory) -> Bench:
    reason = sdroot.unavailable_reason()
    if reason:
        _skip_or_fail(f"systemd group: {reason}")
    try:
        kernel = runner.find_linux_uml()
    except runner.VcanHarnessError as exc:
        _skip_or_fail(f"systemd group: no user-mode Linux: {exc}")
    spec = sdroot.RootSpec(checkout=ROOT, modules=provision.modules_dir_for(kernel))
    cached = sdroot.cached_root(spec) is not None
    try:
        root = sdroot.build(spec)
    except sdroot.SystemdRootError as exc:
        _skip_or_fail(f"systemd group: cannot build the guest root: {exc}")
    marker = json.loads((root / sdroot.MARKER).read_text())
    base = Path(tempfile.mkdtemp(prefix="bevhil-sd-", dir="/tmp"))
    seeded = {}

    def prepare(job: Path) -> None:
        # $NUMBA_CACHE_DIR/bevhil-<hash of the sources> (bevhil._jit.cache_dir)
        numba_dir = "bevhil-" + _jit.CACHE_DIR.name.split("-", 1)[1]
        (job / "params.json").write_text(json.dumps({"checkout": str(ROOT),
                                                     "numba_dir": numba_dir}))
        (job / "ecu.log").write_text("\n".join(ecu_log()) + "\n")
        seeded["numba"] = _seed_numba_cache(job)

    try:
        result = sdguest.boot(root, ["/usr/bin/python3", str(GUEST_CHECKS), sdguest.GUEST_JOB],
                              mounts=[ROOT], tmpfs=TMPFS, kernel=kernel, timeout=GUEST_TIMEOUT_S, base=base,
                              prepare=prepare)
    except sdguest.SystemdGuestError as exc:
        _skip_or_fail(f"systemd group: {exc}")
    try:
        results = json.loads((result.job / "results.json").read_text())
    except (OSError, ValueError) as exc:
        stderr = (result.job / "stderr").read_text(errors="replace")[-3000:]
        pytest.fail(f"expected results.json from the guest job, but got {exc}; job exit "
                    f"{result.status}; stderr: {stderr}")
    figures = {"root_cached": cached, "debootstrap_s": marker.get("debootstrap_s"),
               "venv_s": marker.get("venv_s"), "boot_to_job_s": result.boot_s,
               "guest_total_s": result.total_s, "numba_cache_seeded": seeded.get("numba"),
               "job_status": result.status}
    print(f"\nsystemd guest: {json.dumps(figures)}")  # shown with -s / in the CI log
    yield Bench(results, result.upper, result.job, figures)
    if os.environ.get("BEVHIL_KEEP_GUEST"):
        print(f"systemd guest kept: {base}")
    else:
        shutil.rmtree(base, ignore_errors=True)
