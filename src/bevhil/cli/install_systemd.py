"""``bevhil install-systemd``: install the systemd unit, networkd files and a config.

Installs, under ``--prefix`` (default ``/``):

* ``etc/systemd/system/bevhil@.service``              the template unit
* ``etc/systemd/system/bevhil@NAME.service.d/IF.conf`` with ``--interface IF`` only
* ``etc/systemd/network/80-vcan0.netdev``, ``80-vcan0.network``, ``80-can0.network``
* ``etc/sysusers.d/bevhil.conf``                       the ``bevhil`` system user
* ``etc/modules-load.d/bevhil.conf``                   can, can_raw, vcan at boot
* ``etc/bevhil/NAME.toml``                             from ``configs/bev-realistic.toml``
  (an existing config is never overwritten)
* ``usr/local/bin/bevhil``                             symlink to ``VENV/bin/bevhil``

Then, only for ``--prefix /`` on a machine where systemd is running
(``/run/systemd/system`` exists) and without ``--no-reload``, runs
``systemd-sysusers`` and ``systemctl daemon-reload``. It never enables or
starts anything: it prints the ``systemctl enable --now`` command instead.

The unit files come from the source checkout (``<repo>/systemd``) or, in an
installed wheel, from the package data ``bevhil/data/systemd``.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import bevhil
from bevhil.errors import ConfigError

UNIT_NAME = "bevhil@.service"
DROPIN_EXAMPLE = "bevhil@bench.service.d/can0.conf"
BINARY = "usr/local/bin/bevhil"

# (path under the systemd source directory, path under --prefix)
FILES = (
    (UNIT_NAME, f"etc/systemd/system/{UNIT_NAME}"),
    ("network/80-vcan0.netdev", "etc/systemd/network/80-vcan0.netdev"),
    ("network/80-vcan0.network", "etc/systemd/network/80-vcan0.network"),
    ("network/80-can0.network", "etc/systemd/network/80-can0.network"),
    ("sysusers.d/bevhil.conf", "etc/sysusers.d/bevhil.conf"),
    ("modules-load.d/bevhil.conf", "etc/modules-load.d/bevhil.conf"),
)

_NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*\Z")
_IFACE_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,14}\Z")  # IFNAMSIZ - 1


_CAN_NAME_RE = re.compile(r"(v|vx|sl)?can\d+\Z")  # can0, vcan0, vxcan0, slcan0
ARPHRD_CAN = 280  # /sys/class/net/IF/type of a CAN interface (linux/if_arp.h)
_ARPHRD_NAMES = {1: "an Ethernet interface", 772: "the loopback interface",
                 776: "an IPv6-in-IPv4 tunnel", 65534: "a tunnel (no link layer)"}


SYS_NET = Path("/sys/class/net")


def check_can_interface(interface: str, sys_net: Path | None = None) -> None:
    """``interface`` is a CAN interface: an existing one of type CAN, or, not there (yet:
    an adapter not plugged in, a vcan networkd creates), one named like can0 or vcan0."""
    dev = (SYS_NET if sys_net is None else sys_net) / interface
    try:
        kind = int((dev / "type").read_text().strip())
    except (OSError, ValueError):
        kind = None
    if kind == ARPHRD_CAN:
        return
    if kind is not None:
        what = _ARPHRD_NAMES.get(kind, f"an interface of link type {kind}")
        raise ConfigError(f"--interface: expected a CAN interface such as can0 or vcan0, "
                          f"but got {interface!r}, {what}")
    if not _CAN_NAME_RE.match(interface):
        raise ConfigError(f"--interface: expected a CAN interface such as can0 or vcan0 (or "
                          f"an existing interface of type CAN), but got {interface!r}")


def _package_root() -> Path:
    return Path(bevhil.__file__).resolve().parent


def systemd_source_candidates() -> list[Path]:
    """Where the unit files may be: the checkout's ``systemd/``, then package data."""
    pkg = _package_root()
    return [pkg.parents[1] / "systemd", pkg / "data" / "systemd"]


def example_config_candidates() -> list[Path]:
    """Where the example config may be: the checkout's ``configs/``, then package data."""
    pkg = _package_root()
    return [pkg.parents[1] / "configs" / "bev-realistic.toml",
            pkg / "data" / "configs" / "bev-realistic.toml"]


def find_systemd_source() -> Path:
    candidates = systemd_source_candidates()
    for cand in candidates:
        if (cand / UNIT_NAME).is_file():
            return cand
    raise ConfigError(
        f"systemd unit files: expected {UNIT_NAME} in one of "
        f"{', '.join(str(c) for c in candidates)}, but found none"
    )


def find_example_config() -> Path:
    candidates = example_config_candidates()
    for cand in candidates:
        if cand.is_file():
            return cand
    raise ConfigError(
        "example config: expected configs/bev-realistic.toml in the source checkout "
        f"(looked in {', '.join(str(c) for c in candidates)}), but found none; "
        "pass --example-config FILE"
    )


@dataclasses.dataclass(frozen=True)
class Action:
    """One step of the installation. ``kind`` is 'file', 'config' or 'symlink'."""

    kind: str
    dest: Path
    content: bytes = b""
    source: Path | None = None
    link_target: Path | None = None

    def state(self) -> str:
        """'new', 'update', 'unchanged' or 'keep' (existing config left alone)."""
        if self.kind == "symlink":
            if not os.path.lexists(self.dest):
                return "new"
            if self.dest.is_symlink() and Path(os.readlink(self.dest)) == self.link_target:
                return "unchanged"
            return "update"
        if not self.dest.exists():
            return "new"
        if self.dest.read_bytes() == self.content:
            return "unchanged"
        return "keep" if self.kind == "config" else "update"


def _under(prefix: Path, rel: str) -> Path:
    return prefix.joinpath(*rel.split("/"))


def plan_install(
    prefix: Path,
    venv: Path,
    config_name: str,
    interface: str | None = None,
    example_config: Path | None = None,
) -> list[Action]:
    """Work out what to install; nothing is written. Raises ConfigError on bad input."""
    if not _NAME_RE.match(config_name):
        raise ConfigError(
            "--config-name: expected letters, digits, '_', '-' or '.' (a systemd instance name), "
            f"but got {config_name!r}"
        )
    if interface is not None and not _IFACE_RE.match(interface):
        raise ConfigError(
            f"--interface: expected a network interface name such as can0 or vcan0, but got {interface!r}"
        )
    if interface is not None:
        check_can_interface(interface)
    venv_bin = venv / "bin" / "bevhil"
    if not venv_bin.exists():
        raise ConfigError(
            f"--venv: expected a virtualenv with bin/bevhil (pip install bevhil into it), "
            f"but {venv_bin} does not exist"
        )
    src = find_systemd_source()
    actions: list[Action] = []
    for rel_src, rel_dest in FILES:
        path = src / rel_src
        if not path.is_file():
            raise ConfigError(f"systemd file: expected {path}, but it does not exist")
        actions.append(Action("file", _under(prefix, rel_dest), path.read_bytes(), source=path))
    if interface is not None:
        path = src / DROPIN_EXAMPLE
        text = path.read_text(encoding="utf-8")
        text = text.replace("bevhil@bench", f"bevhil@{config_name}").replace("can0", interface)
        dest = _under(prefix, f"etc/systemd/system/bevhil@{config_name}.service.d/{interface}.conf")
        actions.append(Action("file", dest, text.encode("utf-8"), source=path))
    cfg = example_config if example_config is not None else find_example_config()
    if not cfg.is_file():
        raise ConfigError(f"--example-config: expected a TOML file, but {cfg} does not exist")
    actions.append(
        Action("config", _under(prefix, f"etc/bevhil/{config_name}.toml"), cfg.read_bytes(), source=cfg)
    )
    actions.append(Action("symlink", _under(prefix, BINARY), link_target=venv_bin.absolute()))
    return actions


def _write_atomic(dest: Path, content: bytes, mode: int = 0o644) -> None:
    dest.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=dest.parent, prefix=f".{dest.name}.")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(content)
        os.chmod(tmp, mode)
        os.replace(tmp, dest)
    except BaseException:
        if os.path.lexists(tmp):
            os.unlink(tmp)
        raise


def apply(action: Action) -> None:
    """Carry out one action (caller has checked :meth:`Action.state`)."""
    if action.kind == "symlink":
        action.dest.parent.mkdir(parents=True, exist_ok=True)
        if os.path.lexists(action.dest):
            if action.dest.is_dir() and not action.dest.is_symlink():
                raise ConfigError(f"{action.dest}: expected a file or symlink, but got a directory")
            action.dest.unlink()
        assert action.link_target is not None  # every symlink action names its target
        os.symlink(action.link_target, action.dest)
    else:
        _write_atomic(action.dest, action.content)


def systemd_running(run_dir: Path = Path("/run/systemd/system")) -> bool:
    """True if systemd is PID 1 (the test ``sd_booted(3)`` uses)."""
    return run_dir.is_dir()


def _default_venv() -> Path:
    return Path(sys.prefix)


def add_parser(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "install-systemd",
        help="install the bevhil@.service unit, networkd files and a config",
        description="Install the bevhil@.service systemd unit, systemd-networkd files for "
        "can0/vcan0, the bevhil system user and a config /etc/bevhil/NAME.toml under --prefix.",
    )
    p.add_argument("--prefix", type=Path, default=Path("/"), help="install root (default /)")
    p.add_argument(
        "--venv",
        type=Path,
        default=None,
        help="virtualenv holding bevhil; /usr/local/bin/bevhil links to VENV/bin/bevhil "
        "(default: the running interpreter's prefix)",
    )
    p.add_argument("--config-name", default="bench", help="instance name NAME (default bench)")
    p.add_argument(
        "--interface",
        default=None,
        metavar="IF",
        help="also install a drop-in binding bevhil@NAME to the CAN interface IF (can0, vcan0)",
    )
    p.add_argument(
        "--example-config",
        type=Path,
        default=None,
        metavar="FILE",
        help="config to install as /etc/bevhil/NAME.toml (default: the shipped bev-realistic)",
    )
    p.add_argument("--dry-run", action="store_true", help="show what would be done, change nothing")
    p.add_argument("--no-reload", action="store_true", help="do not run systemd-sysusers / daemon-reload")
    return p


def run(args: argparse.Namespace) -> int:
    prefix = Path(args.prefix)
    venv = Path(args.venv) if args.venv is not None else _default_venv()
    actions = plan_install(prefix, venv, args.config_name, args.interface, args.example_config)
    verb = "would install" if args.dry_run else "installed"
    for action in actions:
        state = action.state()
        shown = action.dest
        if action.kind == "symlink":
            what = f"{shown} -> {action.link_target}"
        else:
            what = f"{shown} (from {action.source})"
        if state == "unchanged":
            print(f"unchanged      {what}")
            continue
        if state == "keep":
            print(f"kept existing  {shown} (differs from {action.source}; not overwritten)")
            continue
        if not args.dry_run:
            apply(action)
        label = verb if state == "new" else ("would update" if args.dry_run else "updated")
        print(f"{label:<14} {what}")

    is_root_prefix = prefix.resolve() == Path("/")
    if args.dry_run:
        print("dry run: nothing written, systemd not reloaded")
    elif args.no_reload:
        print("--no-reload: run `systemd-sysusers && systemctl daemon-reload` yourself")
    elif not is_root_prefix:
        print(f"prefix {prefix} is not /: systemd not reloaded")
    elif not systemd_running():
        print("systemd is not running (/run/systemd/system missing): systemd not reloaded")
    else:
        for cmd in (["systemd-sysusers"], ["systemctl", "daemon-reload"]):
            exe = shutil.which(cmd[0])
            if exe is None:
                print(f"skipped        {' '.join(cmd)} ({cmd[0]} not found)")
                continue
            proc = subprocess.run([exe, *cmd[1:]], check=False)
            if proc.returncode != 0:
                raise ConfigError(f"{' '.join(cmd)}: expected exit status 0, but got {proc.returncode}")
            print(f"ran            {' '.join(cmd)}")

    name = args.config_name
    print()
    print("next steps:")
    print("  systemctl enable --now systemd-networkd   # brings up can0/vcan0 from /etc/systemd/network")
    print(f"  edit /etc/bevhil/{name}.toml")
    if args.interface is None:
        print(f"  bind to an interface: bevhil install-systemd --config-name {name} --interface can0")
    print(f"  systemctl enable --now bevhil@{name}.service")
    print(f"  systemctl status bevhil@{name}; journalctl -u bevhil@{name} -f")
    return 0
