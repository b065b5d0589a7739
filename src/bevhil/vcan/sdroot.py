"""The root folder of a systemd guest: Debian 12 by debootstrap, built once and cached.

A user-mode Linux guest can boot with systemd as PID 1 from a folder of the host
(``rootfstype=hostfs hostfs=DIR``, see :mod:`bevhil.vcan.sdguest`). This module makes that
folder, the way a bench PC is set up (README, "A bench from scratch"):
1. ``debootstrap --variant=minbase --include=PACKAGES bookworm`` from Debian's archive;
2. the guest kernel's CAN modules copied to ``lib/modules/<release>/`` (the guest's
   ``modprobe`` and systemd-networkd look there);
3. ``python3 -m venv /opt/bevhil/venv`` with the guest's own Python, then ``pip install -e
   CHECKOUT`` in a chroot, from wheels that the host's pip downloads while debootstrap
   runs (the chroot needs no network; the checkout is bind-mounted at its own path for the install and
   mounted from the host at each boot, so the sources are always the current ones).

The result lives in ``CACHE/<hash of the inputs>/`` (``$BEVHIL_SYSTEMD_ROOT_CACHE``, else
``~/.cache/bevhil/systemd-root``) and is reused while the inputs (suite, mirror, packages,
debootstrap's version, the kernel modules, bevhil's dependencies, the checkout path) stay
the same. It is never booted directly: each boot gets an overlay on top of it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import hashlib
import json
import logging
import os
import shutil
import subprocess
import sys
import tempfile
import time
import tomllib
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import IO

from bevhil.errors import BevhilError
from bevhil.vcan import provision, runner

log = logging.getLogger(__name__)

CACHE_ENV = "BEVHIL_SYSTEMD_ROOT_CACHE"
SUITE = "bookworm"
#: What the guest needs besides minbase: systemd as PID 1 with udev, dbus and networkd
#: (in systemd), ip and modprobe, Python with venv, cansend/candump, ps.
PACKAGES = ("systemd", "systemd-sysv", "udev", "dbus", "iproute2", "kmod", "python3",
            "python3-venv", "can-utils", "procps")
VENV = "/opt/bevhil/venv"
MARKER = "bevhil-root.json"
#: Only these parts of the kernel's module tree are copied (plus the modules.* indexes).
MODULE_PARTS = ("kernel/net/can", "kernel/drivers/net/can")


class SystemdRootError(BevhilError):
    """The guest root cannot be built here: not root, no debootstrap, the archive or the
    package index unreachable, pip failing."""


@dataclasses.dataclass(frozen=True)
class RootSpec:
    """The inputs of a guest root; their hash names its cache folder."""

    checkout: Path
    modules: Path  # the kernel's module tree, ``<dir>/<release>/kernel/...``
    mirror: str = "http://deb.debian.org/debian"
    suite: str = SUITE
    packages: tuple[str, ...] = PACKAGES

    def requirements(self) -> list[str]:
        """bevhil's runtime dependencies and build requirements, from pyproject.toml."""
        pyproject = self.checkout / "pyproject.toml"
        try:
            data = tomllib.loads(pyproject.read_text(encoding="utf-8"))
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise SystemdRootError(f"{pyproject}: expected bevhil's pyproject.toml, but got {exc}") from exc
        return [*data["project"]["dependencies"], *data["build-system"]["requires"]]

    def releases(self) -> list[str]:
        found = sorted(p.name for p in self.modules.iterdir() if (p / "kernel").is_dir()) \
            if self.modules.is_dir() else []
        if not found:
            raise SystemdRootError(f"kernel modules: expected {self.modules}/<release>/kernel/, "
                                   f"but found none")
        return found

    def key(self) -> dict:
        return {"suite": self.suite, "mirror": self.mirror, "packages": list(self.packages),
                "debootstrap": _debootstrap_version(), "releases": self.releases(),
                "modules": str(self.modules.resolve()), "requirements": self.requirements(),
                "checkout": str(self.checkout.resolve()), "venv": VENV, "python": "python3"}

    def digest(self) -> str:
        return hashlib.sha256(json.dumps(self.key(), sort_keys=True).encode()).hexdigest()[:16]


def default_cache(env: Mapping[str, str] | None = None) -> Path:
    env = os.environ if env is None else env
    if env.get(CACHE_ENV):
        return Path(env[CACHE_ENV])
    cache = env.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(cache, "bevhil", "systemd-root")


def _debootstrap_version() -> str:
    try:
        out = subprocess.run(["dpkg-query", "-W", "-f=${Version}", "debootstrap"],
                             capture_output=True, text=True, check=False)
    except OSError:
        return "unknown"
    return out.stdout.strip() or "unknown"


def unavailable_reason() -> str | None:
    """None when a root can be built here, else why not (root, debootstrap, chroot)."""
    if os.geteuid() != 0:
        return "building the systemd guest root needs root (debootstrap, chroot, mount)"
    for tool in ("debootstrap", "chroot", "mount"):
        if shutil.which(tool) is None:
            return f"{tool}: expected on PATH (Debian: apt-get install debootstrap), but it is missing"
    return None


def cached_root(spec: RootSpec, cache: Path | None = None) -> Path | None:
    """The complete cached root for *spec*, or None."""
    root = (cache or default_cache()) / spec.digest()
    return root if (root / MARKER).is_file() else None


def _run(argv: Sequence[str], what: str, env: Mapping[str, str] | None = None,
         log_file: Path | None = None) -> None:
    log.info("%s: %s", what, " ".join(argv))
    out = open(log_file, "ab") if log_file else subprocess.DEVNULL  # noqa: SIM115
    try:
        proc = subprocess.run(list(argv), stdout=out, stderr=subprocess.PIPE, env=env,
                              check=False)
    except OSError as exc:
        raise SystemdRootError(f"{what}: expected {argv[0]} to run, but got {exc}") from exc
    finally:
        if not isinstance(out, int):  # the log file opened above
            out.close()
    if proc.returncode != 0:
        tail = proc.stderr.decode(errors="replace").strip().splitlines()[-3:]
        raise SystemdRootError(f"{what}: expected exit status 0, but got {proc.returncode}: "
                               f"{' / '.join(tail) or 'no message'}")


def _start(argv: Sequence[str], what: str, log_file: Path) -> tuple[subprocess.Popen, IO]:
    """Start *argv* in the background (its stderr to a temporary file); see :func:`_finish`."""
    log.info("%s: %s", what, " ".join(argv))
    err = tempfile.TemporaryFile()
    try:
        with open(log_file, "ab") as out:
            proc = subprocess.Popen(list(argv), stdout=out, stderr=err)
    except OSError as exc:
        err.close()
        raise SystemdRootError(f"{what}: expected {argv[0]} to run, but got {exc}") from exc
    return proc, err


def _finish(started: tuple[subprocess.Popen, IO], what: str) -> None:
    proc, err = started
    rc = proc.wait()
    err.seek(0)
    tail = err.read().decode(errors="replace").strip().splitlines()[-3:]
    err.close()
    if rc != 0:
        raise SystemdRootError(f"{what}: expected exit status 0, but got {rc}: "
                               f"{' / '.join(tail) or 'no message'}")


@contextlib.contextmanager
def bind_mount(source: Path, target: Path, read_only: bool = True) -> Iterator[Path]:
    """``mount --bind source target`` for the duration of the block."""
    target.mkdir(parents=True, exist_ok=True)
    _run(["mount", "--bind", str(source), str(target)], f"bind-mount {source}")
    try:
        if read_only:
            _run(["mount", "-o", "remount,bind,ro", str(target)], f"read-only {target}")
        yield target
    finally:
        subprocess.run(["umount", "-l", str(target)], check=False)


def copy_modules(modules: Path, releases: Sequence[str], root: Path) -> None:
    """The CAN part of the kernel's module tree (and its indexes) into root/lib/modules."""
    for release in releases:
        src, dst = modules / release, root / "lib" / "modules" / release
        dst.mkdir(parents=True, exist_ok=True)
        for index in src.glob("modules.*"):
            shutil.copy2(index, dst / index.name)
        for part in MODULE_PARTS:
            if (src / part).is_dir():
                shutil.copytree(src / part, dst / part, symlinks=True, dirs_exist_ok=True)


def build(spec: RootSpec, cache: Path | None = None, python: str = sys.executable) -> Path:
    """Build the root for *spec* into the cache (or return the cached one). A second caller
    for the same inputs (``make test``'s prebuild beside the test group) waits for the
    first one's build instead of running its own."""
    reason = unavailable_reason()
    if reason:
        raise SystemdRootError(reason)
    cache = cache or default_cache()
    found = cached_root(spec, cache)
    if found:
        return found
    cache.mkdir(parents=True, exist_ok=True)
    with open(cache / f".lock-{spec.digest()}", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        return _build_locked(spec, cache, python)


def _build_locked(spec: RootSpec, cache: Path, python: str) -> Path:
    found = cached_root(spec, cache)
    if found:  # built by the caller we waited for
        return found
    final = cache / spec.digest()
    work = cache / f".build-{spec.digest()}-{os.getpid()}"
    shutil.rmtree(work, ignore_errors=True)
    shutil.rmtree(final, ignore_errors=True)  # an incomplete one, without a marker
    cache.mkdir(parents=True, exist_ok=True)
    build_log = cache / f"{spec.digest()}.log"
    build_log.write_text("")
    times: dict[str, float] = {}
    t0 = time.monotonic()
    wheels = cache / f".wheels-{spec.digest()}-{os.getpid()}"
    try:
        # The host's pip (its index and cache) fetches the wheels while debootstrap runs:
        # the chroot needs no network.
        download = _start(
            [python, "-m", "pip", "download", "--quiet", "--only-binary=:all:",
             "--dest", str(wheels), *spec.requirements()], "pip download", build_log)
        try:
            _run(["debootstrap", "--variant=minbase", f"--include={','.join(spec.packages)}",
                  spec.suite, str(work), spec.mirror], "debootstrap", log_file=build_log)
        except BaseException:
            download[0].kill()
            download[0].wait()
            download[1].close()
            raise
        _finish(download, "pip download")
        times["debootstrap_s"] = time.monotonic() - t0
        copy_modules(spec.modules, spec.releases(), work)
        t1 = time.monotonic()
        _run(["chroot", str(work), "python3", "-m", "venv", VENV], "python3 -m venv",
             log_file=build_log)
        checkout = spec.checkout.resolve()
        env = {"PATH": "/usr/sbin:/usr/bin:/sbin:/bin", "HOME": "/root", "LANG": "C.UTF-8"}
        with bind_mount(wheels, work / "tmp" / "bevhil-wheels"), \
                bind_mount(checkout, work / checkout.relative_to("/"), read_only=False):
            _run(["chroot", str(work), f"{VENV}/bin/pip", "install", "--quiet", "--no-index",
                  "--find-links", "/tmp/bevhil-wheels", "-e", str(checkout)],
                 "pip install -e (in the guest root)", env=env, log_file=build_log)
        (work / "tmp" / "bevhil-wheels").rmdir()
        times["venv_s"] = time.monotonic() - t1
        marker = {"key": spec.key(), "built_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ",
                                                                time.gmtime()), **times}
        (work / MARKER).write_text(json.dumps(marker, indent=1) + "\n")
        try:
            os.replace(work, final)
        except OSError:  # another build of the same inputs finished first
            if cached_root(spec, cache) is None:
                raise
            shutil.rmtree(work, ignore_errors=True)
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        raise
    finally:
        shutil.rmtree(wheels, ignore_errors=True)
    log.info("systemd guest root built in %.0f s: %s", time.monotonic() - t0, final)
    return final


def prebuild(checkout: Path) -> int:
    """Build the root for *checkout* with the provisioned kernel's modules, if the systemd
    group can run here at all (else nothing: the group itself says why). ``make test``
    runs it in the background during the vcan group, so the group does not wait for
    debootstrap."""

    if unavailable_reason():
        return 0
    try:
        kernel = runner.find_linux_uml()
        spec = RootSpec(checkout=checkout, modules=provision.modules_dir_for(kernel))
        if cached_root(spec) is None:
            build(spec)
    except (BevhilError, OSError) as exc:  # the group reports it again, with the reason
        log.warning("systemd guest root prebuild: %s", exc)
        return 1
    return 0


if __name__ == "__main__":  # python -m bevhil.vcan.sdroot CHECKOUT
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    sys.exit(prebuild(Path(sys.argv[1] if len(sys.argv) > 1 else ".").resolve()))
