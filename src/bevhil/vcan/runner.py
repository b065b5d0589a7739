"""Run a command with SocketCAN vcan interfaces up: natively, or inside user-mode Linux.

Where the kernel has vcan, the interfaces are created (``modprobe vcan``, ``ip link
add ... type vcan``; an existing one is used as it is) and the command runs
directly. Otherwise the command runs inside a user-mode Linux guest
(``/usr/bin/linux.uml``, Debian package ``user-mode-linux``) whose root is the
host's ``/`` (hostfs): the same files, venv and working directory, the caller's
environment, and the interfaces up. Facts behind the choices made here are in
``/work/shared/vcan-uml.md`` and ``docs/vcan.md``.

The guest:

- is pinned to the last CPU this process may use (``taskset``): system calls are
  about 5x cheaper than unpinned;
- runs in its own process group, led by a small bash wrapper tied to this process
  by ``setpriv --pdeathsig TERM``; SIGTERM, SIGINT or SIGHUP to this process, a
  timeout, or this process's death kill that group with SIGKILL (UML forks helper
  processes, which it does not reliably take down itself);
- writes the command's stdout and stderr through raw guest ttys to pipes that this
  process copies, unchanged, to its own fds 1 and 2;
- reads everything else from a job directory (``guest init``: ``uml_init.sh``).

Exit status: the command's own; :data:`EXIT_TIMEOUT` (124) on a timeout;
``128 + N`` when stopped by signal N; :data:`EXIT_HARNESS` (125) when the harness
itself fails (the CLI entry points turn :class:`VcanHarnessError` into that).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import errno
import logging
import os
import re
import resource
import select
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from types import FrameType
from typing import Any

from bevhil.errors import BevhilError
from bevhil.vcan import provision

log = logging.getLogger(__name__)

EXIT_TIMEOUT = 124
EXIT_HARNESS = 125

#: Environment variable naming the linux.uml binary (else a provisioned one, else PATH).
LINUX_UML_ENV = "BEVHIL_LINUX_UML"
#: Environment variable naming the kernel's module tree (``<dir>/<release>/kernel/...``);
#: default: :func:`bevhil.vcan.provision.modules_dir_for` the kernel.
UML_MODULES_ENV = "BEVHIL_UML_MODULES"
#: Seconds from launch until the guest must have started the command (``--boot-timeout``).
BOOT_TIMEOUT_S = 60.0
#: The guest init script, found next to this module (works from a source checkout).
GUEST_INIT = Path(__file__).resolve().with_name("uml_init.sh")

MODES = ("auto", "native", "uml")

# Variables that describe the host session rather than the command's environment:
# they name sockets or services of the host kernel that the guest (another kernel)
# cannot reach, or are set afresh by every shell. All others are passed as they are.
ENV_NOT_PASSED = frozenset(
    {
        "PWD", "OLDPWD", "SHLVL", "_",
        "SSH_AUTH_SOCK", "SSH_AGENT_PID", "GPG_AGENT_INFO",
        "DBUS_SESSION_BUS_ADDRESS", "XDG_RUNTIME_DIR", "DISPLAY", "WAYLAND_DISPLAY",
        "TMUX", "TMUX_PANE", "STY",
        "NOTIFY_SOCKET", "LISTEN_PID", "LISTEN_FDS", "LISTEN_FDNAMES",
        "INVOCATION_ID", "JOURNAL_STREAM",
    }
)  # fmt: skip

_ENV_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")
# Linux interface names: at most 15 bytes, no '/', ':' or white space.
_IFNAME = re.compile(r"[A-Za-z0-9_.-]{1,15}\Z")
_MEM = re.compile(r"[1-9][0-9]*[KMG]?\Z")
_ARPHRD_CAN = 280  # /sys/class/net/<if>/type of a CAN interface
_KILL_GRACE_S = 3.0
# Runs "$@" (taskset ... linux.uml ...) and, on SIGTERM or SIGHUP, SIGKILLs UML's
# process group and its own. UML's main process makes itself a group leader (its
# helpers follow it there), so killing the wrapper's group alone misses them. After
# a normal exit, helpers left in UML's group are killed too.
_GROUP_WRAPPER = (
    'uml=; trap \'[ -n "$uml" ] && kill -KILL -- "-$uml" 2>/dev/null; kill -KILL 0\' TERM HUP; '
    '"$@" & uml=$!; wait "$uml"; rc=$?; kill -KILL -- "-$uml" 2>/dev/null; exit "$rc"'
)


class VcanHarnessError(BevhilError):
    """The harness cannot provide vcan interfaces or run the guest.

    Examples: no vcan in the host kernel and no ``linux.uml``; an invalid interface
    name or memory size; the guest init failed (a kernel module missing); the guest
    stopped before the command finished.
    """


@dataclasses.dataclass(frozen=True)
class HarnessOptions:
    """What to run, and how. Validated by :meth:`validate`."""

    command: tuple[str, ...]
    interfaces: tuple[str, ...] = ("vcan0",)
    timeout: float | None = None  # seconds; None: no limit
    mem: str = "2G"  # guest memory, linux.uml mem= syntax
    mode: str = "auto"  # "auto": native where possible, else UML
    linux_uml: str | None = None  # None: $BEVHIL_LINUX_UML, else provisioned, else PATH
    boot_timeout: float = BOOT_TIMEOUT_S  # seconds until the guest must start the command
    cwd: str | None = None  # None: the current directory
    env: Mapping[str, str] | None = None  # None: os.environ
    keep_job_dir: bool = False

    def validate(self) -> None:
        if not self.command:
            raise VcanHarnessError("command: expected a command after '--', but got none")
        if not self.interfaces:
            raise VcanHarnessError("--interfaces: expected at least one name, but got none")
        for name in self.interfaces:
            if not _IFNAME.match(name):
                raise VcanHarnessError(
                    f"--interfaces: expected names of 1 to 15 characters from "
                    f"[A-Za-z0-9_.-], but got {name!r}"
                )
        if len(set(self.interfaces)) != len(self.interfaces):
            raise VcanHarnessError(
                f"--interfaces: expected distinct names, but got {','.join(self.interfaces)}"
            )
        if self.timeout is not None and not self.timeout > 0:
            raise VcanHarnessError(
                f"--timeout: expected a number of seconds > 0, but got {self.timeout}"
            )
        if not self.boot_timeout > 0:
            raise VcanHarnessError(
                f"--boot-timeout: expected a number of seconds > 0, but got {self.boot_timeout}"
            )
        if not _MEM.match(self.mem):
            raise VcanHarnessError(
                f"--mem: expected a size like 512M or 2G, but got {self.mem!r}"
            )
        if self.mode not in MODES:
            raise VcanHarnessError(f"--mode: expected one of {', '.join(MODES)}, but got {self.mode!r}")


# ---------------------------------------------------------------- arguments


def add_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the harness options to *parser* (shared by scripts/vcan-run and the CLI)."""
    parser.add_argument(
        "--interfaces",
        default="vcan0",
        metavar="IF[,IF...]",
        help="vcan interfaces to bring up (default: vcan0)",
    )
    parser.add_argument(
        "--timeout",
        type=float,
        default=None,
        metavar="SECONDS",
        help=f"kill the command (and guest) after this long; exit status {EXIT_TIMEOUT}",
    )
    parser.add_argument(
        "--boot-timeout",
        type=float,
        default=BOOT_TIMEOUT_S,
        metavar="SECONDS",
        help=f"give up on a guest that has not started CMD after this long (default: {BOOT_TIMEOUT_S:g})",
    )
    parser.add_argument("--mem", default="2G", help="guest memory under UML (default: 2G)")
    parser.add_argument(
        "--mode",
        choices=MODES,
        default="auto",
        help="native: host kernel's vcan only; uml: always a guest; auto (default): "
        "native where the kernel has vcan, else UML",
    )
    parser.add_argument(
        "--linux-uml",
        default=None,
        metavar="PATH",
        help=f"the UML kernel binary (default: ${LINUX_UML_ENV}, else the one "
        "scripts/provision-uml provisioned, else linux.uml on PATH)",
    )
    parser.add_argument(
        "--keep-job-dir",
        action="store_true",
        help="keep the guest's job directory (console log, env file) and log its path",
    )
    parser.add_argument(
        "command",
        nargs=argparse.REMAINDER,
        metavar="-- CMD ...",
        help="the command to run, after '--'",
    )
    return parser


def options_from_args(args: argparse.Namespace) -> HarnessOptions:
    command = list(args.command)
    if command and command[0] == "--":
        command = command[1:]
    options = HarnessOptions(
        command=tuple(command),
        interfaces=tuple(n.strip() for n in args.interfaces.split(",") if n.strip()),
        timeout=args.timeout,
        boot_timeout=args.boot_timeout,
        mem=args.mem,
        mode=args.mode,
        linux_uml=args.linux_uml,
        keep_job_dir=args.keep_job_dir,
    )
    options.validate()
    return options


def build_parser(prog: str = "vcan-run") -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=prog,
        description="Run CMD with SocketCAN vcan interfaces up: natively where the kernel "
        "has vcan, else inside user-mode Linux. Exits with CMD's status.",
        epilog=f"exit status: CMD's; {EXIT_TIMEOUT} on timeout; 128+N on signal N; "
        f"{EXIT_HARNESS} when the harness fails",
    )
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    return add_arguments(parser)


def parse_args(argv: Sequence[str]) -> HarnessOptions:
    return options_from_args(build_parser().parse_args(list(argv)))


# ---------------------------------------------------------------- native vcan


def _can_bind_reason(ifname: str) -> str | None:
    """None when an AF_CAN raw socket can be bound to *ifname*, else why not."""
    if not hasattr(socket, "AF_CAN"):
        return "this Python has no socket.AF_CAN"
    try:
        with socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as sock:
            sock.bind((ifname,))
    except OSError as exc:
        return f"cannot bind an AF_CAN raw socket to {ifname}: {exc}"
    return None


def native_vcan_reason(ifname: str = "vcan0") -> str | None:
    """None when *ifname* exists here as a CAN interface usable from a socket, else why not."""
    type_file = Path("/sys/class/net", ifname, "type")
    try:
        if_type = int(type_file.read_text().strip())
    except FileNotFoundError:
        return f"{type_file.parent} does not exist"
    except (OSError, ValueError) as exc:
        return f"cannot read {type_file}: {exc}"
    if if_type != _ARPHRD_CAN:
        return f"{ifname}: expected a CAN interface (type {_ARPHRD_CAN}), but got type {if_type}"
    return _can_bind_reason(ifname)


def _quiet_run(argv: Sequence[str]) -> tuple[int, str]:
    try:
        proc = subprocess.run(list(argv), capture_output=True, text=True, check=False)
    except OSError as exc:
        return 127, str(exc)
    return proc.returncode, (proc.stderr or proc.stdout).strip()


def setup_native(interfaces: Sequence[str]) -> str | None:
    """Bring *interfaces* up on the host kernel. None on success, else why not.

    Existing CAN interfaces are used as they are (brought up if down). Interfaces
    created here are left in place afterwards, as ``modprobe`` leaves its module:
    another run may be using them.
    """
    missing = [n for n in interfaces if not Path("/sys/class/net", n).exists()]
    if missing:
        if not Path("/sys/module/vcan").exists() and shutil.which("modprobe"):
            _quiet_run(["modprobe", "-q", "vcan"])
        for name in missing:
            rc, why = _quiet_run(["ip", "link", "add", "dev", name, "type", "vcan"])
            if rc != 0:
                return f"ip link add dev {name} type vcan: {why or f'exit status {rc}'}"
    for name in interfaces:
        with contextlib.suppress(OSError, ValueError):
            if int(Path("/sys/class/net", name, "flags").read_text(), 16) & 0x1:  # IFF_UP
                continue
        rc, why = _quiet_run(["ip", "link", "set", name, "up"])
        if rc != 0:
            return f"ip link set {name} up: {why or f'exit status {rc}'}"
    for name in interfaces:
        reason = native_vcan_reason(name)
        if reason:
            return reason
    return None


# ---------------------------------------------------------------- guest job


def find_linux_uml(explicit: str | None = None, env: Mapping[str, str] | None = None) -> str:
    """The UML kernel binary: *explicit*, else ``$BEVHIL_LINUX_UML``, else the kernel
    ``scripts/provision-uml`` provisioned (:func:`bevhil.vcan.provision.provisioned_kernel`),
    else ``linux.uml`` on PATH."""
    env = os.environ if env is None else env
    wanted = explicit or env.get(LINUX_UML_ENV)
    if wanted:
        path = wanted if os.sep in wanted else shutil.which(wanted, path=env.get("PATH"))
        if path and os.path.isfile(path) and os.access(path, os.X_OK):
            return path
        source = "--linux-uml" if explicit else f"${LINUX_UML_ENV}"
        raise VcanHarnessError(
            f"linux.uml ({source}): expected an executable file, but {wanted!r} is not one"
        )
    provisioned = provision.provisioned_kernel(provision.default_prefix(env))
    if provisioned:
        return str(provisioned)
    path = shutil.which("linux.uml", path=env.get("PATH"))
    if path:
        return path
    raise VcanHarnessError(
        "linux.uml: expected the user-mode Linux kernel on PATH, but it is not installed "
        "(Debian: apt-get install user-mode-linux kmod; or scripts/provision-uml)"
    )


def find_modules(linux_uml: str, env: Mapping[str, str] | None = None) -> Path:
    """The module tree of *linux_uml*: ``$BEVHIL_UML_MODULES``, else next to the kernel."""
    env = os.environ if env is None else env
    if env.get(UML_MODULES_ENV):
        path = Path(env[UML_MODULES_ENV])
        if not path.is_dir():
            raise VcanHarnessError(
                f"${UML_MODULES_ENV}: expected a directory of kernel modules, but {str(path)!r} is not one"
            )
        return path
    return provision.modules_dir_for(linux_uml)


def guest_env(env: Mapping[str, str]) -> dict[str, str]:
    """The part of *env* passed to the command in the guest (see ENV_NOT_PASSED)."""
    passed = {}
    for key, value in env.items():
        if key in ENV_NOT_PASSED or not _ENV_NAME.match(key) or "\0" in value:
            log.debug("environment variable %r not passed to the guest", key)
            continue
        passed[key] = value
    return passed


def write_env_file(path: Path, env: Mapping[str, str]) -> None:
    """Write *env* as ``export KEY='value'`` lines that bash can source back exactly."""
    lines = [f"export {key}={shlex.quote(value)}\n" for key, value in sorted(env.items())]
    path.write_text("".join(lines), encoding="utf-8", errors="surrogateescape")


def _tty_size(fd: int) -> str | None:
    if not os.isatty(fd):
        return None
    try:
        size = os.get_terminal_size(fd)
    except OSError:
        return "24 80"
    return f"{size.lines} {size.columns}"


def _job_base() -> str:
    """A host directory for job dirs that the guest sees too and a kernel command line can name.

    The guest mounts its own /dev, /proc and /sys over the host's, and the kernel
    command line splits on white space.
    """
    base = tempfile.gettempdir()
    shadowed = any(base == p or base.startswith(p + "/") for p in ("/dev", "/proc", "/sys"))
    if shadowed or any(c.isspace() or c in "\"'" for c in base):
        log.debug("temporary directory %r not usable by the guest; using /tmp", base)
        return "/tmp"
    return base


def write_job(
    job_dir: Path, options: HarnessOptions, stdout_fd: int, stderr_fd: int, modules: Path | None = None
) -> Path:
    """Fill *job_dir* for the guest init; return the path of its init script."""
    env = os.environ if options.env is None else options.env
    if modules is not None:
        (job_dir / "modules").write_bytes(os.fsencode(str(modules)))
    cwd = os.path.abspath(options.cwd or os.getcwd())
    (job_dir / "argv").write_bytes(b"".join(os.fsencode(a) + b"\0" for a in options.command))
    (job_dir / "cwd").write_bytes(os.fsencode(cwd))
    write_env_file(job_dir / "env.sh", guest_env(env))
    (job_dir / "interfaces").write_text("".join(f"{n}\n" for n in options.interfaces))
    groups = " ".join(str(g) for g in os.getgroups()) or str(os.getgid())
    (job_dir / "ids").write_text(f"{os.getuid()} {os.getgid()} {groups.replace(' ', ',')}\n")
    for name, fd in (("stdout.tty", stdout_fd), ("stderr.tty", stderr_fd)):
        size = _tty_size(fd)
        if size:
            (job_dir / name).write_text(size + "\n")
    init = job_dir / "init.sh"
    shutil.copyfile(GUEST_INIT, init)
    init.chmod(0o755)
    return init


def last_cpu() -> int | None:
    try:
        return max(os.sched_getaffinity(0))
    except (AttributeError, OSError, ValueError):
        return None


def uml_command(
    linux_uml: str, job_dir: Path, init: Path, mem: str, fds: Mapping[str, int]
) -> list[str]:
    """The host command line that boots the guest (*fds*: con0, con1, con2 host fds)."""
    prefix: list[str] = []
    setpriv = shutil.which("setpriv")
    if setpriv:
        prefix += [setpriv, "--pdeathsig", "TERM"]
    else:
        log.warning("setpriv (util-linux) not found: the guest will outlive a SIGKILL of vcan-run")
    # UML forks helper processes and does not reliably take them down when it gets
    # SIGTERM (seen under load), so a wrapper gets the pdeathsig and our SIGTERM and
    # turns them into SIGKILL of UML's process group and its own.
    prefix += ["/bin/bash", "-c", _GROUP_WRAPPER, "bevhil-vcan-guest"]
    taskset, cpu = shutil.which("taskset"), last_cpu()
    if taskset and cpu is not None:
        prefix += [taskset, "-c", str(cpu)]
    else:
        log.warning("taskset (util-linux) not found: the guest runs unpinned, system calls ~5x slower")
    return prefix + [
        linux_uml,
        f"mem={mem}",
        "rootfstype=hostfs",
        "rw",
        f"init={init}",
        "con=null",
        "ssl=null",
        f"con0=null,fd:{fds['con0']}",
        f"con1=null,fd:{fds['con1']}",
        f"con2=null,fd:{fds['con2']}",
        f"uml_dir={job_dir / 'uml'}",
        f"umid=bevhil-{os.getpid()}",
        "quiet",
    ]


# ---------------------------------------------------------------- supervision


class _Stopped(Exception):
    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum


class _SignalGuard:
    """While active, the first SIGTERM, SIGINT or SIGHUP raises :class:`_Stopped`.

    Set ``cleaning = True`` before killing the child: signals that arrive during the
    clean-up (a second Ctrl-C) are then ignored, so they cannot cut it short.
    Signal handlers can only be installed from the main thread; elsewhere this does
    nothing (the caller's own handling applies).
    """

    SIGNALS = (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)

    def __init__(self) -> None:
        self.cleaning = False
        # what signal.signal returns (and takes back)
        self._previous: dict[int, Callable[[int, FrameType | None], Any] | int | None] = {}

    def _handler(self, signum: int, frame: object) -> None:
        if not self.cleaning:
            self.cleaning = True
            raise _Stopped(signum)

    def __enter__(self) -> _SignalGuard:
        if threading.current_thread() is threading.main_thread():
            self._previous = {s: signal.signal(s, self._handler) for s in self.SIGNALS}
        return self

    def __exit__(self, *exc: object) -> None:
        for s, h in self._previous.items():
            signal.signal(s, h)


def _exited(pid: int) -> bool:
    """Whether child *pid* has exited, without reaping it (its pid stays reserved)."""
    try:
        info = os.waitid(os.P_PID, pid, os.WEXITED | os.WNOHANG | os.WNOWAIT)
    except ChildProcessError:
        return True
    return info is not None


def _wait_exit(pid: int, timeout: float | None) -> bool:
    """Wait until child *pid* exits (not reaping it) or *timeout* s pass; True if it exited."""
    deadline = None if timeout is None else time.monotonic() + timeout
    pidfd = None
    with contextlib.suppress(AttributeError, OSError):
        pidfd = os.pidfd_open(pid)
    try:
        while not _exited(pid):
            left = None if deadline is None else deadline - time.monotonic()
            if left is not None and left <= 0:
                return False
            if pidfd is not None:
                select.select([pidfd], [], [], left)
            else:
                time.sleep(0.05 if left is None else min(0.05, left))
        return True
    finally:
        if pidfd is not None:
            os.close(pidfd)


def _wait_guest(pid: int, started_file: Path, timeout: float | None, boot_timeout: float) -> str:
    """Wait for the guest: ``"exited"``, ``"timeout"`` or ``"boot-timeout"``.

    Until *started_file* appears (the guest init started the command) the wait is cut
    at *boot_timeout*: a guest that cannot boot costs seconds, not the whole timeout.
    """
    launched = time.monotonic()
    deadline = None if timeout is None else launched + timeout
    boot_deadline = launched + boot_timeout
    while not started_file.exists():
        if _wait_exit(pid, 0.05):
            return "exited"
        now = time.monotonic()
        if deadline is not None and now >= deadline:
            return "timeout"
        if now >= boot_deadline and not started_file.exists():
            return "boot-timeout"
    left = None if deadline is None else max(0.0, deadline - time.monotonic())
    return "exited" if _wait_exit(pid, left) else "timeout"


def _kill_group(proc: subprocess.Popen, first: int = signal.SIGTERM) -> None:
    """Signal *proc*'s process group (its own: start_new_session), then SIGKILL what is left.

    The leader is not reaped until the end, so the group id cannot be reused by an
    unrelated process meanwhile: only our own guest is signalled.
    """
    if not _exited(proc.pid):
        with contextlib.suppress(ProcessLookupError):
            os.kill(proc.pid, first)
        _wait_exit(proc.pid, _KILL_GRACE_S)
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()


def _write_all(fd: int, data: bytes) -> bool:
    view = memoryview(data)
    while view:
        try:
            n = os.write(fd, view)
        except InterruptedError:
            continue
        except BlockingIOError:
            select.select([], [fd], [])
            continue
        except OSError as exc:
            if exc.errno in (errno.EPIPE, errno.EBADF):
                return False
            raise
        view = view[n:]
    return True


def _relay(src: int, dst: int) -> None:
    """Copy bytes from pipe *src* to *dst* until EOF; keep draining if *dst* goes away."""
    writable = True
    try:
        while True:
            try:
                chunk = os.read(src, 1 << 16)
            except InterruptedError:
                continue
            if not chunk:
                return
            if writable:
                writable = _write_all(dst, chunk)
    finally:
        os.close(src)


@contextlib.contextmanager
def _no_core_dumps() -> Iterator[None]:
    """A UML that panics aborts: keep it from writing a 2 GB core file."""
    soft, hard = resource.getrlimit(resource.RLIMIT_CORE)
    resource.setrlimit(resource.RLIMIT_CORE, (0, hard))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_CORE, (soft, hard))


def _tail(path: Path, lines: int = 15) -> str:
    try:
        text = path.read_text(errors="replace")
    except OSError:
        return "(no console log)"
    return "\n".join(text.splitlines()[-lines:])


def run_uml(options: HarnessOptions, stdout_fd: int = 1, stderr_fd: int = 2) -> int:
    """Run the command inside a UML guest; return its exit status (see module doc)."""
    linux_uml = find_linux_uml(options.linux_uml, options.env)
    modules = find_modules(linux_uml, options.env)
    job_dir = Path(tempfile.mkdtemp(prefix="bevhil-vcan-", dir=_job_base()))
    launched = time.time()  # the guest's wall clock equals the host's
    log.info("guest kernel %s, modules %s", linux_uml, modules)
    try:
        init = write_job(job_dir, options, stdout_fd, stderr_fd, modules)
        console = job_dir / "console.log"
        with contextlib.ExitStack() as stack:
            con_fd = os.open(console, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
            stack.callback(os.close, con_fd)
            out_r, out_w = os.pipe()
            err_r, err_w = os.pipe()
            cmd = uml_command(
                linux_uml, job_dir, init, options.mem, {"con0": con_fd, "con1": out_w, "con2": err_w}
            )
            log.debug("booting guest: %s", shlex.join(cmd))
            for stream in (sys.stdout, sys.stderr):
                with contextlib.suppress(Exception):
                    stream.flush()
            try:
                with _no_core_dumps():
                    proc = subprocess.Popen(
                        cmd,
                        stdin=subprocess.DEVNULL,
                        stdout=con_fd,  # UML's own messages, not the guest's
                        stderr=con_fd,
                        pass_fds=(con_fd, out_w, err_w),
                        start_new_session=True,
                        env=dict(os.environ),
                    )
            except OSError as exc:
                for fd in (out_r, out_w, err_r, err_w):
                    os.close(fd)
                raise VcanHarnessError(f"{linux_uml}: expected to start, but got {exc}") from exc
            os.close(out_w)
            os.close(err_w)
            relays = [
                threading.Thread(target=_relay, args=(out_r, stdout_fd), daemon=True),
                threading.Thread(target=_relay, args=(err_r, stderr_fd), daemon=True),
            ]
            for t in relays:
                t.start()
            outcome: int | None = None
            boot_failed = False
            with _SignalGuard() as guard:
                try:
                    waited = _wait_guest(proc.pid, job_dir / "started", options.timeout, options.boot_timeout)
                    if waited == "timeout":
                        outcome = EXIT_TIMEOUT
                        log.error("timed out after %g s: killing the guest (pid %d)", options.timeout, proc.pid)
                    boot_failed = waited == "boot-timeout"
                except _Stopped as stop:
                    outcome = 128 + stop.signum
                    name = signal.Signals(stop.signum).name
                    log.error("stopped by %s: killing the guest (pid %d)", name, proc.pid)
                finally:
                    guard.cleaning = True
                    # Also after a normal power-off: SIGKILL any UML helper left in the group.
                    _kill_group(proc)
                    for t in relays:
                        t.join(timeout=5.0)
        if outcome is not None:
            return outcome
        if boot_failed:
            raise VcanHarnessError(
                f"guest: expected {linux_uml} to start the command within "
                f"{options.boot_timeout:g} s (--boot-timeout), but it had not; killed it. "
                f"Console: {_console_summary(console)}{_keep_hint(options)}"
            )
        return _guest_status(job_dir, proc.returncode, console, launched, linux_uml, options)
    finally:
        if options.keep_job_dir:
            log.warning("job directory kept: %s", job_dir)
        else:
            shutil.rmtree(job_dir, ignore_errors=True)


#: Console lines of guests that die at boot, and what to do about each.
KNOWN_CRASHES = (
    (
        "ptrace set fp regs failed",
        "this kernel cannot run on this host's CPU (its ptrace writes of the FPU state are "
        "smaller than the CPU's, which AMX enlarges): run scripts/provision-uml (make "
        "sysdeps does) for one that boots here, or set $BEVHIL_LINUX_UML (docs/vcan.md)",
    ),
)
_CONSOLE_MARKERS = ("Kernel panic", "ptrace", "BUG:", "Oops", "not syncing", "error", "failed")


def _console_summary(console: Path) -> str:
    """The most telling line of a guest's console log (first marker line, else the last)."""
    try:
        lines = [ln.strip() for ln in console.read_text(errors="replace").splitlines() if ln.strip()]
    except OSError:
        return "(no console log)"
    if not lines:
        return "(console log empty)"
    for marker in _CONSOLE_MARKERS:
        for line in lines:
            if marker in line:
                return line
    return lines[-1]


def diagnose_console(console: Path) -> tuple[str, str | None]:
    """(the telling console line, advice for a known crash or None)."""
    summary = _console_summary(console)
    with contextlib.suppress(OSError):
        text = console.read_text(errors="replace")
        for needle, advice in KNOWN_CRASHES:
            if needle in text:
                line = next(ln.strip() for ln in text.splitlines() if needle in ln)
                panic = next((ln.strip() for ln in text.splitlines() if "Kernel panic" in ln), None)
                return (f"{line} / {panic}" if panic else line), advice
    return summary, None


def _keep_hint(options: HarnessOptions) -> str:
    return "" if options.keep_job_dir else " (--keep-job-dir keeps the whole console log)"


def _guest_status(
    job_dir: Path,
    uml_rc: int,
    console: Path,
    launched: float,
    linux_uml: str = "linux.uml",
    options: HarnessOptions | None = None,
) -> int:
    started_file = job_dir / "started"
    with contextlib.suppress(OSError, ValueError):
        started = float(started_file.read_text())
        log.info("guest started the command %.2f s after launch", started - launched)
    try:
        return int((job_dir / "status").read_text().strip())
    except (OSError, ValueError):
        pass
    error_file = job_dir / "init-error"
    if error_file.exists():
        raise VcanHarnessError(
            f"guest init: expected vcan up and the command started, but got: "
            f"{error_file.read_text(errors='replace').strip()}"
        )
    log.debug("guest console log tail:\n%s", _tail(console))
    line, advice = diagnose_console(console)
    hint = _keep_hint(options) if options is not None else ""
    if not started_file.exists():
        raise VcanHarnessError(
            f"guest: expected {linux_uml} to boot and start the command, but it died first "
            f"(exit status {uml_rc}): {line}; "
            + (advice or f"the guest's console log says no more{hint}")
        )
    raise VcanHarnessError(
        f"guest: expected the command's exit status in {job_dir}/status, but the guest "
        f"stopped without one (linux.uml exit status {uml_rc}): {line}{hint}"
    )


def run_native(options: HarnessOptions) -> int:
    """Run the command on the host (interfaces already up); return its exit status."""
    env = dict(os.environ if options.env is None else options.env)
    cmd = list(options.command)
    setpriv = shutil.which("setpriv")
    if setpriv:  # the command dies with us, as the guest would
        cmd = [setpriv, "--pdeathsig", "TERM", "--", *cmd]
    try:
        proc = subprocess.Popen(cmd, cwd=options.cwd, env=env)
    except OSError as exc:
        raise VcanHarnessError(f"{options.command[0]}: expected a command to run, but got {exc}") from exc
    with _SignalGuard() as guard:
        try:
            first: int
            if _wait_exit(proc.pid, options.timeout):
                return proc.wait()
            outcome, first = EXIT_TIMEOUT, signal.SIGTERM
            log.error("timed out after %g s: killing the command (pid %d)", options.timeout, proc.pid)
        except _Stopped as stop:
            outcome, first = 128 + stop.signum, stop.signum
            name = signal.Signals(stop.signum).name
            log.error("stopped by %s: passing it on to the command (pid %d)", name, proc.pid)
        guard.cleaning = True
        if not _exited(proc.pid):
            with contextlib.suppress(ProcessLookupError):
                os.kill(proc.pid, first)
            if not _wait_exit(proc.pid, _KILL_GRACE_S):
                with contextlib.suppress(ProcessLookupError):
                    os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    return outcome


def choose_mode(options: HarnessOptions) -> str:
    """'native' or 'uml' for *options*; raises when neither way works."""
    reason = None
    if options.mode in ("auto", "native"):
        reason = setup_native(options.interfaces)
        if reason is None:
            return "native"
        if options.mode == "native":
            raise VcanHarnessError(f"native vcan: expected {','.join(options.interfaces)} up, but {reason}")
        log.info("no native vcan (%s); using user-mode Linux", reason)
    try:
        find_linux_uml(options.linux_uml, options.env)
    except VcanHarnessError as exc:
        if options.mode == "uml":
            raise
        raise VcanHarnessError(
            f"vcan: expected either vcan in this kernel or user-mode Linux, but got neither: "
            f"native: {reason}; {exc}"
        ) from None
    return "uml"


def run(options: HarnessOptions, stdout_fd: int = 1, stderr_fd: int = 2) -> int:
    """Run ``options.command`` with the vcan interfaces up; return its exit status."""
    options.validate()
    mode = choose_mode(options)
    log.info("running %s with %s up (%s)", shlex.join(options.command), ",".join(options.interfaces), mode)
    if mode == "native":
        return run_native(options)
    return run_uml(options, stdout_fd, stderr_fd)


def main(argv: Sequence[str] | None = None, prog: str = "vcan-run") -> int:
    """Entry point of scripts/vcan-run."""
    parser = build_parser(prog)
    args = parser.parse_args(sys.argv[1:] if argv is None else list(argv))
    logging.basicConfig(
        level=logging.WARNING - 10 * min(args.verbose, 2), format=f"{prog}: %(message)s"
    )
    try:
        return run(options_from_args(args))
    except VcanHarnessError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return EXIT_HARNESS


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
