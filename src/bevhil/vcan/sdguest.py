"""Boot a user-mode Linux guest with systemd as PID 1 and run one job in it.

The guest's root is an overlay on a cached root folder (:mod:`bevhil.vcan.sdroot`):
``lowerdir`` the root (never changed), ``upperdir`` this boot's own folder, so every boot
starts from the same clean bench and leaves what it wrote (journal, ``/var/lib/bevhil``,
the job's results) in its upper folder for the host to read afterwards. The kernel boots
``rootfstype=hostfs hostfs=MERGED init=/lib/systemd/systemd``; the bevhil checkout is
bind-mounted read-only at its own path inside MERGED on the host (hostfs reaches nothing
outside ``hostfs=``, its own mounts included), so the guest's editable install sees the
current sources.

The job is a command run by a ``Type=oneshot`` unit, ``bevhil-job.service``, wanted by
multi-user.target, with the job folder ``/bevhil-job`` (``JOB`` on the host); the unit
powers the guest off when the command ends, whatever its exit status (written to
``/bevhil-job/status``). The UML process is supervised as the vcan harness does it
(:mod:`bevhil.vcan.runner`): pinned to one CPU, in its own process group, killed with
its helpers on a timeout or when this process dies.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import shlex
import shutil
import subprocess
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from bevhil.errors import BevhilError
from bevhil.vcan import runner

log = logging.getLogger(__name__)

GUEST_JOB = "/bevhil-job"
JOB_UNIT = "bevhil-job.service"

_UNIT = """\
[Unit]
Description=bevhil guest job (bevhil.vcan.sdguest)
After=multi-user.target
Wants=multi-user.target

[Service]
Type=oneshot
WorkingDirectory={job}
ExecStart=/bin/sh {job}/run.sh
ExecStopPost=/bin/sh -c 'echo "$EXIT_STATUS" > {job}/status; sync'
ExecStopPost=/bin/systemctl --no-block poweroff
TimeoutStartSec=infinity
StandardOutput=journal

[Install]
WantedBy=multi-user.target
"""


class SystemdGuestError(BevhilError):
    """The systemd guest could not be booted or did not run its job to the end."""


@dataclasses.dataclass(frozen=True)
class GuestResult:
    """What a boot left: the job's exit status and folders, and the boot's times."""

    status: int | None  # the job command's exit status; None if it never finished
    job: Path  # the job folder on the host (``/bevhil-job`` in the guest)
    upper: Path  # everything the guest wrote, by its guest path
    console: Path
    boot_s: float  # launch to the job unit starting (from the guest's own timestamps)
    total_s: float  # launch to power-off


def _overlay(root: Path, base: Path) -> tuple[Path, Path]:
    upper, work, merged = base / "upper", base / "work", base / "merged"
    for d in (upper, work, merged):
        d.mkdir(parents=True, exist_ok=True)
    opts = f"lowerdir={root},upperdir={upper},workdir={work}"
    proc = subprocess.run(["mount", "-t", "overlay", "overlay", "-o", opts, str(merged)],
                          capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise SystemdGuestError(f"overlay on {root}: expected mount -t overlay to succeed, but "
                                f"got: {proc.stderr.strip() or proc.returncode}")
    return upper, merged


def write_job_files(upper: Path, command: Sequence[str], tmpfs: Sequence[str] = (),
                    rebinds: Sequence[tuple[str, str]] = ()) -> Path:
    """Put the job unit, its script, its wants link and an fstab of *tmpfs* into *upper*;
    *rebinds* are (guest source, guest target) read-only binds mounted after the tmpfs
    (systemd orders a mount after the one its path is under)."""
    job = upper / GUEST_JOB.lstrip("/")
    job.mkdir(parents=True, exist_ok=True)
    system = upper / "etc" / "systemd" / "system"
    (system / "multi-user.target.wants").mkdir(parents=True, exist_ok=True)
    (system / JOB_UNIT).write_text(_UNIT.format(job=GUEST_JOB))
    (job / "run.sh").write_text(f"exec {shlex.join(command)} > {GUEST_JOB}/stdout "
                                f"2> {GUEST_JOB}/stderr\n")
    (system / "multi-user.target.wants" / JOB_UNIT).symlink_to(f"../{JOB_UNIT}")
    (upper / "etc" / "hostname").write_text("bench\n")
    (upper / "etc" / "fstab").write_text(
        "".join(f"tmpfs {d} tmpfs mode=0755 0 0\n" for d in tmpfs)
        + "".join(f"{src} {dst} none bind,ro 0 0\n" for src, dst in rebinds))
    for d in tmpfs:
        (upper / d.lstrip("/")).mkdir(parents=True, exist_ok=True)
    return job


def _bind_read_only(source: Path, merged: Path, at: Path | None = None) -> Path:
    target = merged / (at or source).relative_to("/")
    target.mkdir(parents=True, exist_ok=True)
    for argv in (["mount", "--bind", str(source), str(target)],
                 ["mount", "-o", "remount,bind,ro", str(target)]):
        proc = subprocess.run(argv, capture_output=True, text=True, check=False)
        if proc.returncode != 0:
            raise SystemdGuestError(f"{' '.join(argv)}: expected exit status 0, but got "
                                    f"{proc.returncode}: {proc.stderr.strip()}")
    return target


def uml_command(kernel: str, merged: Path, base: Path, mem: str, console_fd: int) -> list[str]:
    prefix: list[str] = []
    if shutil.which("setpriv"):
        prefix += ["setpriv", "--pdeathsig", "TERM"]
    prefix += ["/bin/bash", "-c", runner._GROUP_WRAPPER, "bevhil-systemd-guest"]
    cpu = runner.last_cpu()
    if shutil.which("taskset") and cpu is not None:
        prefix += ["taskset", "-c", str(cpu)]
    return prefix + [kernel, f"mem={mem}", "rootfstype=hostfs", f"hostfs={merged}", "rw",
                     "init=/lib/systemd/systemd", "con=null", "ssl=null",
                     f"con0=null,fd:{console_fd}", f"uml_dir={base / 'uml'}",
                     f"umid=bevhil-sd-{os.getpid()}", "quiet", "systemd.show_status=0"]


def boot(root: Path, command: Sequence[str], *, mounts: Sequence[Path] = (),
         tmpfs: Sequence[str] = (),
         kernel: str | None = None, mem: str = "2G", timeout: float = 600.0,
         base: Path | None = None, prepare: Callable[[Path], object] | None = None) -> GuestResult:
    """Boot *root* under an overlay, run *command* as the job, wait for the power-off.

    *prepare*, if given, is called with the job folder (on the host) before the boot, to
    put input files there. *mounts* are host folders bind-mounted read-only at their own
    paths. *tmpfs* are guest folders that get a tmpfs: hostfs creates every file as the
    host user that runs UML (root here), whoever creates it in the guest, so a folder where
    an unprivileged guest user (``User=bevhil``) makes files and later writes to them
    must not be on hostfs. The overlay is unmounted afterwards; the upper folder stays
    in *base* (a new temporary folder if None) for the caller to read and remove.
    """
    kernel = kernel or runner.find_linux_uml()
    base = Path(base) if base else Path(tempfile.mkdtemp(prefix="bevhil-sd-"))
    upper, merged = _overlay(root, base)
    binds: list[Path] = []
    rebinds: list[tuple[str, str]] = []
    try:
        for m in mounts:
            m = Path(m).resolve()
            binds.append(_bind_read_only(m, merged))
            if any(m.is_relative_to(d) for d in tmpfs):
                # a checkout under /tmp: the guest's tmpfs on /tmp hides it, so it is bound
                # a second time outside and again onto its own path after the tmpfs
                alias = Path("/opt/bevhil-binds") / str(len(rebinds))
                binds.append(_bind_read_only(m, merged, alias))
                rebinds.append((str(alias), str(m)))
        job = write_job_files(upper, command, tmpfs, rebinds)
        if prepare is not None:
            prepare(job)
        console = base / "console.log"
        t0 = time.time()
        with contextlib.ExitStack() as stack:
            con_fd = os.open(console, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
            stack.callback(os.close, con_fd)
            cmd = uml_command(kernel, merged, base, mem, con_fd)
            log.info("booting systemd guest: %s", shlex.join(cmd))
            with runner._no_core_dumps():
                proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=con_fd,
                                        stderr=con_fd, pass_fds=(con_fd,),
                                        start_new_session=True)
            try:
                if not runner._wait_exit(proc.pid, timeout):
                    log.error("systemd guest: timed out after %g s; killing it", timeout)
            finally:
                runner._kill_group(proc)
        total = time.time() - t0
    finally:
        for target in reversed(binds):
            subprocess.run(["umount", str(target)], check=False)
        subprocess.run(["umount", str(merged)], check=False)
    job = upper / GUEST_JOB.lstrip("/")
    status = None
    with contextlib.suppress(OSError, ValueError):
        status = int((job / "status").read_text().strip() or "-1")
    boot_s = float("nan")
    with contextlib.suppress(OSError, ValueError):
        boot_s = float((job / "started").read_text()) - t0
    if status is None:
        raise SystemdGuestError(
            f"systemd guest: expected the job to finish and power the guest off within "
            f"{timeout:g} s, but it did not (linux.uml exit {proc.returncode}); console: "
            f"{runner._console_summary(console)} ({console})")
    return GuestResult(status, job, upper, console, boot_s, total)
