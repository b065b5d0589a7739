"""Provide a user-mode Linux that boots on this host, whatever its CPU.

Debian 12's ``linux.uml`` (6.1) and Debian 13's (6.12) panic at init on hosts whose
CPU has AMX: the host kernel takes a ``PTRACE_SETREGSET NT_X86_XSTATE`` write only
with the full xstate size, which AMX enlarges, and those kernels write a fixed,
smaller buffer (``userspace - ptrace set fp regs failed, errno = 14``). Debian
unstable's ``user-mode-linux`` (7.2 and later) boots there.

:func:`ensure` probes the candidates with a short boot (the harness's own guest
running ``true`` with vcan0 up) and returns the first that works: ``$BEVHIL_LINUX_UML``
if set (never replaced), a kernel provisioned earlier, ``linux.uml`` on PATH. Where
none boots it provisions one into a private prefix, never over the system's files:
1. ``dists/<suite>/InRelease`` from Debian's archive, its signature checked with
   ``gpgv`` against Debian's archive keyring;
2. ``main/binary-amd64/Packages.xz``, checked against the SHA256 that InRelease gives;
3. the ``user-mode-linux`` and ``libc6`` packages named by that index (pool file
   names change with every upload), each checked against the index's SHA256 and size;
4. both unpacked with ``dpkg-deb -x`` into ``PREFIX/<version>/``, and the kernel's
   interpreter and rpath pointed at that glibc (``patchelf``): UML re-executes
   ``/proc/self/exe``, so starting it through the loader does not work;
5. a boot probe; only then ``PREFIX/current`` is pointed at it (atomically), which
   is what the harness looks for (:func:`provisioned_kernel`).

Stdlib only: it runs from ``scripts/provision-uml`` before or without the venv.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import fcntl
import hashlib
import json
import logging
import lzma
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

from bevhil.errors import BevhilError

log = logging.getLogger(__name__)

PREFIX_ENV = "BEVHIL_UML_PREFIX"
MIRROR_ENV = "BEVHIL_DEBIAN_MIRROR"
DEFAULT_MIRROR = "http://deb.debian.org/debian"
DEFAULT_SUITE = "unstable"
KEYRING = Path("/usr/share/keyrings/debian-archive-keyring.gpg")
PACKAGES = ("user-mode-linux", "libc6")
#: A probe boots a guest, runs ``true`` with vcan0 up and powers off: about 2 s.
PROBE_TIMEOUT_S = 60.0
_FETCH_TIMEOUT_S = 60.0
_FETCH_TRIES = 3
# The binary's path inside the unpacked package, and its module tree.
KERNEL_REL = Path("usr/bin/linux.uml")
MODULES_REL = Path("usr/lib/uml/modules")
LIBC_REL = Path("usr/lib/x86_64-linux-gnu")


class ProvisionError(BevhilError):
    """No user-mode Linux could be probed or provisioned; the message says why."""


def default_prefix(env: Mapping[str, str] | None = None) -> Path:
    """``$BEVHIL_UML_PREFIX``, else ``${XDG_CACHE_HOME:-~/.cache}/bevhil/uml``."""
    env = os.environ if env is None else env
    if env.get(PREFIX_ENV):
        return Path(env[PREFIX_ENV])
    cache = env.get("XDG_CACHE_HOME") or os.path.join(env.get("HOME") or os.path.expanduser("~"), ".cache")
    return Path(cache, "bevhil", "uml")


def provisioned_kernel(prefix: Path | None = None) -> Path | None:
    """The kernel provisioned under *prefix* (``current/usr/bin/linux.uml``), if any."""
    kernel = (prefix or default_prefix()) / "current" / KERNEL_REL
    return kernel if kernel.is_file() and os.access(kernel, os.X_OK) else None


def modules_dir_for(kernel: str | os.PathLike[str]) -> Path:
    """The module tree that belongs to *kernel*: ``<bin>/../lib/uml/modules``.

    For Debian's ``/usr/bin/linux.uml`` that is ``/usr/lib/uml/modules``, for a
    provisioned ``PREFIX/<v>/usr/bin/linux.uml`` it is ``PREFIX/<v>/usr/lib/uml/modules``.
    """
    return Path(os.path.realpath(kernel)).parent.parent / "lib" / "uml" / "modules"


# ---------------------------------------------------------------- probing


@dataclasses.dataclass(frozen=True)
class Probe:
    kernel: str
    ok: bool
    reason: str  # "" when ok
    seconds: float


def probe(kernel: str, timeout: float = PROBE_TIMEOUT_S, modules: str | None = None) -> Probe:
    """Boot *kernel* with the harness's guest, run ``true`` with vcan0 up, power off."""
    from bevhil.vcan import runner  # noqa: PLC0415  (circular: runner imports this module)

    env = dict(os.environ)
    env.pop(runner.LINUX_UML_ENV, None)
    if modules:
        env[runner.UML_MODULES_ENV] = modules
    else:
        env.pop(runner.UML_MODULES_ENV, None)
    options = runner.HarnessOptions(
        command=("true",), mode="uml", linux_uml=kernel, timeout=timeout, env=env, cwd="/"
    )
    started = time.monotonic()
    with open(os.devnull, "wb") as null:
        try:
            rc = runner.run(options, stdout_fd=null.fileno(), stderr_fd=null.fileno())
        except runner.VcanHarnessError as exc:
            return Probe(kernel, False, str(exc), time.monotonic() - started)
    seconds = time.monotonic() - started
    if rc != 0:
        why = "timed out" if rc == runner.EXIT_TIMEOUT else f"exit status {rc}"
        return Probe(kernel, False, f"the guest ran `true` with {why}", seconds)
    return Probe(kernel, True, "", seconds)


# ---------------------------------------------------------------- the archive


def _fetch(url: str) -> bytes:
    last: Exception | None = None
    for attempt in range(1, _FETCH_TRIES + 1):
        try:
            with urllib.request.urlopen(url, timeout=_FETCH_TIMEOUT_S) as response:
                data: bytes = response.read()
                return data
        except (urllib.error.URLError, OSError) as exc:
            last = exc
            log.info("%s: attempt %d of %d failed: %s", url, attempt, _FETCH_TRIES, exc)
            time.sleep(min(4.0, attempt))
    raise ProvisionError(f"download {url}: expected the file, but got {last}")


def _check(what: str, data: bytes, sha256: str, size: int | None = None) -> None:
    if size is not None and len(data) != size:
        raise ProvisionError(f"{what}: expected {size} bytes (from the index), but got {len(data)}")
    digest = hashlib.sha256(data).hexdigest()
    if digest != sha256.lower():
        raise ProvisionError(f"{what}: expected SHA256 {sha256} (from the index), but got {digest}")


def verify_release(inrelease: bytes, keyring: Path = KEYRING) -> str:
    """Check the signature of an InRelease file with ``gpgv``; return its signed text."""
    gpgv = shutil.which("gpgv")
    if gpgv is None:
        raise ProvisionError("gpgv: expected it on PATH to check the archive's signature, but it is not (Debian: gpgv)")
    if not keyring.is_file():
        raise ProvisionError(f"{keyring}: expected Debian's archive keyring, but it does not exist "
                             "(Debian: debian-archive-keyring)")
    with tempfile.TemporaryDirectory(prefix="bevhil-gpgv-") as tmp:
        signed = Path(tmp, "InRelease")
        signed.write_bytes(inrelease)
        out = Path(tmp, "text")
        proc = subprocess.run(
            [gpgv, "--keyring", str(keyring), "--output", str(out), str(signed)],
            capture_output=True, text=True, check=False,
        )
        if proc.returncode != 0:
            last = (proc.stderr.strip().splitlines() or ["no output"])[-1]
            raise ProvisionError(f"InRelease: expected a good signature from {keyring}, but gpgv said: {last}")
        return out.read_text(encoding="utf-8", errors="replace")


def release_sha256(release_text: str, name: str) -> tuple[str, int]:
    """SHA256 and size of *name* (``main/binary-amd64/Packages.xz``) from a Release text."""
    in_sha256 = False
    for line in release_text.splitlines():
        if not line.startswith(" "):
            in_sha256 = line.strip() == "SHA256:"
            continue
        if in_sha256:
            fields = line.split()
            if len(fields) == 3 and fields[2] == name:
                return fields[0], int(fields[1])
    raise ProvisionError(f"InRelease: expected a SHA256 line for {name}, but there is none")


def parse_packages(text: str, wanted: Sequence[str] = PACKAGES) -> dict[str, dict[str, str]]:
    """The stanzas of *wanted* packages in a Packages index (the newest version of each)."""
    found: dict[str, dict[str, str]] = {}
    for stanza in text.split("\n\n"):
        fields: dict[str, str] = {}
        key = None
        for line in stanza.splitlines():
            if line[:1] in (" ", "\t") and key:
                fields[key] += "\n" + line.strip()
            elif ":" in line:
                key, _, value = line.partition(":")
                fields[key] = value.strip()
        name = fields.get("Package")
        if name is not None and name in wanted and fields.get("Architecture") in ("amd64", "all"):
            if name in found:
                log.debug("%s: more than one stanza in the index; keeping the last", name)
            found[name] = fields
    missing = [n for n in wanted if n not in found]
    if missing:
        raise ProvisionError(f"Packages index: expected {', '.join(missing)}, but not found")
    for name, fields in found.items():
        for key in ("Filename", "SHA256", "Size", "Version"):
            if key not in fields:
                raise ProvisionError(f"Packages index: {name}: expected a {key} field, but there is none")
    return found


# ---------------------------------------------------------------- provisioning


@contextlib.contextmanager
def _lock(prefix: Path) -> Iterator[None]:
    prefix.mkdir(parents=True, exist_ok=True)
    with open(prefix / ".lock", "w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        yield


def _run(argv: Sequence[str]) -> None:
    tool = shutil.which(argv[0])
    if tool is None:
        pkg = argv[0] if argv[0] != "dpkg-deb" else "dpkg"
        raise ProvisionError(f"{argv[0]}: expected it on PATH, but it is not installed (Debian: {pkg})")
    proc = subprocess.run([tool, *argv[1:]], capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise ProvisionError(f"{' '.join(argv)}: expected exit status 0, but got {proc.returncode}: "
                             f"{proc.stderr.strip()}")


def provision(
    prefix: Path | None = None,
    mirror: str | None = None,
    suite: str = DEFAULT_SUITE,
    keyring: Path = KEYRING,
) -> Path:
    """Download, check, unpack and patch Debian *suite*'s user-mode Linux; return the kernel.

    Does not point ``PREFIX/current`` at it: :func:`ensure` does that after a probe.
    """
    if platform.machine() != "x86_64":
        raise ProvisionError(f"provisioning: expected an x86_64 host, but this is {platform.machine()}")
    prefix = prefix or default_prefix()
    mirror = (mirror or os.environ.get(MIRROR_ENV) or DEFAULT_MIRROR).rstrip("/")
    index_name = "main/binary-amd64/Packages.xz"
    release = verify_release(_fetch(f"{mirror}/dists/{suite}/InRelease"), keyring)
    sha256, size = release_sha256(release, index_name)
    index_xz = _fetch(f"{mirror}/dists/{suite}/{index_name}")
    _check(f"{suite}/{index_name}", index_xz, sha256, size)
    stanzas = parse_packages(lzma.decompress(index_xz).decode("utf-8", errors="replace"))
    uml = stanzas["user-mode-linux"]
    version = uml["Version"]
    target = prefix / f"{version}-{hashlib.sha256(uml['SHA256'].encode()).hexdigest()[:8]}"
    kernel = target / KERNEL_REL
    if (target / "manifest.json").is_file() and kernel.is_file():
        log.info("reusing %s", target)
        return kernel
    prefix.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=".staging-", dir=prefix))
    try:
        manifest: dict[str, Any] = {"suite": suite, "mirror": mirror, "packages": {}}
        for name in PACKAGES:
            fields = stanzas[name]
            url = f"{mirror}/{fields['Filename']}"
            log.info("downloading %s %s (%s bytes)", name, fields["Version"], fields["Size"])
            data = _fetch(url)
            _check(fields["Filename"], data, fields["SHA256"], int(fields["Size"]))
            deb = staging / Path(fields["Filename"]).name
            deb.write_bytes(data)
            _run(["dpkg-deb", "-x", str(deb), str(staging)])
            deb.unlink()
            manifest["packages"][name] = {k: fields[k] for k in ("Version", "Filename", "SHA256", "Size")}
        staged_kernel = staging / KERNEL_REL
        interpreter = staging / LIBC_REL / "ld-linux-x86-64.so.2"
        for path, what in ((staged_kernel, "the kernel"), (interpreter, "glibc's loader")):
            if not path.is_file():
                raise ProvisionError(f"{path.relative_to(staging)}: expected {what} in the packages, but "
                                     "it is not there")
        # The final paths: patchelf writes them into the binary.
        _run([
            "patchelf",
            "--set-interpreter", str(target / LIBC_REL / "ld-linux-x86-64.so.2"),
            "--set-rpath", str(target / LIBC_REL),
            str(staged_kernel),
        ])
        (staging / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
        if target.exists():
            shutil.rmtree(target)
        os.rename(staging, target)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return kernel


def _point_current(prefix: Path, kernel: Path) -> None:
    version_dir = kernel.parents[len(KERNEL_REL.parts) - 1]
    link = prefix / "current"
    tmp = prefix / f".current-{os.getpid()}"
    with contextlib.suppress(FileNotFoundError):
        tmp.unlink()
    os.symlink(version_dir.name, tmp)
    os.replace(tmp, link)


def candidates(prefix: Path, env: Mapping[str, str]) -> list[tuple[str, str]]:
    """(where, kernel) in the harness's order of preference, existing ones only."""
    from bevhil.vcan.runner import LINUX_UML_ENV  # noqa: PLC0415  (circular, as above)

    found: list[tuple[str, str]] = []
    if env.get(LINUX_UML_ENV):
        found.append((f"${LINUX_UML_ENV}", env[LINUX_UML_ENV]))
        return found
    kernel = provisioned_kernel(prefix)
    if kernel:
        found.append(("provisioned", str(kernel)))
    system = shutil.which("linux.uml", path=env.get("PATH"))
    if system:
        found.append(("PATH", system))
    return found


def ensure(
    prefix: Path | None = None,
    mirror: str | None = None,
    suite: str = DEFAULT_SUITE,
    allow_provision: bool = True,
    env: Mapping[str, str] | None = None,
) -> tuple[str, str]:
    """A kernel that boots here: ``(kernel path, how it was found)``; raises :class:`ProvisionError`."""
    env = os.environ if env is None else env
    prefix = prefix or default_prefix(env)
    failures = []
    for where, kernel in candidates(prefix, env):
        result = probe(kernel, modules=env.get("BEVHIL_UML_MODULES") if where.startswith("$") else None)
        if result.ok:
            log.info("%s (%s) boots here: %.1f s probe", kernel, where, result.seconds)
            return kernel, where
        log.warning("%s (%s) does not boot here: %s", kernel, where, result.reason)
        failures.append(f"{kernel} ({where}): {result.reason}")
        if where.startswith("$"):
            raise ProvisionError(f"${where[1:]}: expected a kernel that boots, but {result.reason}")
    if not allow_provision:
        raise ProvisionError(
            "user-mode Linux: expected a kernel that boots here, but "
            + ("; ".join(failures) or "none is installed")
        )
    started = time.monotonic()
    with _lock(prefix):
        new_kernel = provision(prefix, mirror, suite)
        result = probe(str(new_kernel))
        if not result.ok:
            raise ProvisionError(f"{new_kernel} (provisioned from Debian {suite}): expected it to boot here, "
                                 f"but {result.reason}")
        _point_current(prefix, new_kernel)
    log.warning(
        "provisioned %s from Debian %s in %.1f s (boot probe %.1f s)",
        new_kernel, suite, time.monotonic() - started, result.seconds,
    )
    return str(prefix / "current" / KERNEL_REL), "provisioned"


def main(argv: Sequence[str] | None = None, prog: str = "provision-uml") -> int:
    """Entry point of scripts/provision-uml: print the kernel that boots here."""
    parser = argparse.ArgumentParser(
        prog=prog,
        description="Probe the user-mode Linux kernels here with a short boot; where none "
        "boots, provision Debian's newest into a private prefix. Prints the kernel's path.",
    )
    parser.add_argument("--prefix", type=Path, default=None, help="where to provision (default: "
                                                                  f"${PREFIX_ENV}, else ~/.cache/bevhil/uml)")
    parser.add_argument("--mirror", default=None, help=f"Debian archive (default: ${MIRROR_ENV}, else "
                                                       f"{DEFAULT_MIRROR})")
    parser.add_argument("--suite", default=DEFAULT_SUITE, help="Debian suite to take it from (default: "
                                                               f"{DEFAULT_SUITE})")
    parser.add_argument("--check", action="store_true", help="probe only; never download")
    parser.add_argument("-v", "--verbose", action="count", default=0)
    args = parser.parse_args(sys.argv[1:] if argv is None else list(argv))
    logging.basicConfig(level=logging.WARNING - 10 * min(args.verbose, 2), format=f"{prog}: %(message)s")
    try:
        kernel, where = ensure(args.prefix, args.mirror, args.suite, allow_provision=not args.check)
    except ProvisionError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 1
    print(kernel)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
