"""Bus settings layering and opening the bus with python-can.

Each of ``interface``, ``channel`` and ``bitrate`` is taken from the first layer that
sets it, in this order (highest first):

1. command-line flags (``--interface``, ``--channel``, ``--bitrate``);
2. the environment: ``CAN_INTERFACE``, ``CAN_CHANNEL``, ``CAN_BITRATE`` (python-can's names);
3. the config's ``[bus]`` table (``interface``, ``channel``, ``bitrate``);
4. python-can's own config files (``can.util.load_file_config``: ``~/can.conf``,
   ``~/.canrc``, ``./can.ini``, ... section ``[default]``).

``bitrate`` always has a value from layer 3 (the schema's default, 500000) unless a higher
layer sets it. No interface or channel after all layers is a :class:`BusError`.

:func:`open_bus` opens ``can.Bus(interface=..., channel=..., bitrate=...)``. On
``socketcan`` it passes kernel receive filters (``can_filters`` with exact id and the
11-bit mask, standard frames only) for the ids the plant reads, so the kernel drops the
rest; every other interface (``virtual``, ``pcan``, ...) is opened unchanged, without
filters (the loop counts frames of other ids). Errors are :class:`BusError` naming the
interface and channel.

:func:`reopener` gives the loop a way to open a bus again with exactly the settings and
filters :func:`open_bus` used, after the interface went down or was deleted (a SocketCAN
raw socket is unbound for good when its interface is deleted).
"""

from __future__ import annotations

import errno
import functools
import logging
import os
import socket
import weakref
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import can

from bevhil.config.schema import Bus as BusConfig
from bevhil.errors import BusError

log = logging.getLogger(__name__)

__all__ = ["BusSettings", "resolve_bus_settings", "bus_kwargs", "open_bus", "reopener",
           "ENV_KEYS"]

ENV_KEYS = {"interface": "CAN_INTERFACE", "channel": "CAN_CHANNEL", "bitrate": "CAN_BITRATE"}
_STD_MASK = 0x7FF
#: bus -> (settings, rx ids) it was opened with, for :func:`reopener`.
_OPENED: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


@dataclass(frozen=True)
class BusSettings:
    interface: str
    channel: str
    bitrate: int
    #: Which layer each value came from: ``{"interface": "cli"|"env"|"config"|"can.conf"}``.
    sources: tuple[tuple[str, str], ...] = ()

    def source(self, key: str) -> str:
        return dict(self.sources).get(key, "?")

    def to_dict(self) -> dict:
        return {"interface": self.interface, "channel": self.channel, "bitrate": self.bitrate,
                "sources": dict(self.sources)}


def _bitrate(value: object, where: str) -> int:
    try:
        b = int(str(value).strip(), 10)
    except ValueError:
        raise BusError(f"{where}: expected a bitrate in bit/s, but got {value!r}") from None
    if not 10_000 <= b <= 1_000_000:
        raise BusError(f"{where}: expected a bitrate in 10000..1000000 bit/s, but got {b}")
    return b


def resolve_bus_settings(cli: Mapping[str, object] | None = None,
                         cfg_bus: BusConfig | None = None,
                         environ: Mapping[str, str] | None = None,
                         file_config: Mapping[str, str] | None = None) -> BusSettings:
    """Merge the four layers (see the module docstring). ``file_config=None`` reads
    python-can's config files; pass ``{}`` to ignore them."""
    env = os.environ if environ is None else environ
    if file_config is None:
        try:
            file_config = can.util.load_file_config()
        except Exception as exc:  # a broken can.conf should not hide the other layers
            log.warning("python-can config files: %s; ignored", exc)
            file_config = {}
    layers: list[tuple[str, dict[str, Any]]] = [
        ("cli", {k: v for k, v in (cli or {}).items() if v not in (None, "")}),
        ("env", {k: env[e] for k, e in ENV_KEYS.items() if env.get(e)}),
        ("config", {k: getattr(cfg_bus, k) for k in ENV_KEYS
                    if cfg_bus is not None and getattr(cfg_bus, k, None) not in (None, "")}),
        ("can.conf", {k: file_config[k] for k in ENV_KEYS if file_config.get(k)}),
    ]
    out, src = {}, {}
    for key in ENV_KEYS:
        for name, layer in layers:
            if key in layer:
                out[key], src[key] = layer[key], name
                break
    for key in ("interface", "channel"):
        if key not in out:
            raise BusError(f"bus {key}: expected one from --{key}, ${ENV_KEYS[key]}, "
                           f"[bus] {key} in the config or python-can's config file, "
                           f"but none is set")
    if "bitrate" not in out:
        out["bitrate"], src["bitrate"] = 500000, "default"
    where = {"cli": "--bitrate", "env": "CAN_BITRATE", "config": "[bus] bitrate",
             "can.conf": "python-can config bitrate", "default": "bitrate"}[src["bitrate"]]
    return BusSettings(str(out["interface"]), str(out["channel"]),
                       _bitrate(out["bitrate"], where), tuple(sorted(src.items())))


def bus_kwargs(settings: BusSettings, rx_ids: Iterable[int] = (),
               filters: Iterable[Mapping[str, Any]] | None = None, fd: bool = False) -> dict:
    """Keyword arguments for ``can.Bus`` (kernel filters on socketcan only).

    *rx_ids* are standard ids; *filters* (python-can ``can_filters`` dicts, e.g.
    :meth:`bevhil.node.tables.NodeTables.rx_filters`) take their place when given. *fd*
    opens the bus for CAN FD frames."""
    kw = {"interface": settings.interface, "channel": settings.channel,
          "bitrate": settings.bitrate}
    if fd:
        kw["fd"] = True
    if settings.interface == "socketcan":
        if filters is not None:
            kw["can_filters"] = [dict(f) for f in filters]
        else:
            kw["can_filters"] = [{"can_id": int(i), "can_mask": _STD_MASK, "extended": False}
                                 for i in sorted(set(rx_ids))]
    elif settings.interface == "virtual":
        kw.pop("bitrate")  # virtual has no bitrate; keep its kwargs clean
    return kw


def open_bus(settings: BusSettings, rx_ids: Iterable[int] = (), *,
             filters: Iterable[Mapping[str, Any]] | None = None, fd: bool = False) -> can.BusABC:
    """Open the bus; :class:`BusError` names interface and channel on failure."""
    rx_ids = tuple(rx_ids)
    filters = None if filters is None else tuple(dict(f) for f in filters)
    kw = bus_kwargs(settings, rx_ids, filters, fd)
    try:
        bus = can.Bus(**kw)
    except Exception as exc:  # CanError, OSError, ImportError, ValueError by backend
        detail = " ".join(str(exc).split()) or type(exc).__name__
        code = getattr(exc, "errno", None) or getattr(exc.__cause__, "errno", None)
        hint = ""
        if code == errno.EAFNOSUPPORT or "Errno 97" in detail:
            hint = ("; this kernel has no CAN: run it under `bevhil vcan-run -- ...` "
                    "(docs/vcan.md), or use --interface virtual")
        raise BusError(f"bus {settings.interface}:{settings.channel}: expected to open the "
                       f"interface, but got {type(exc).__name__}: {detail}{hint}") from exc
    log.info("bus %s:%s open (%s)%s", settings.interface, settings.channel,
             bus.channel_info, " with kernel filters" if "can_filters" in kw else "")
    try:
        _OPENED[bus] = (settings, rx_ids, filters, fd)
    except TypeError:  # pragma: no cover - a backend object that takes no weak reference
        pass
    return bus


def reopener(bus: can.BusABC) -> Callable[[], can.BusABC] | None:
    """A zero-argument callable that opens a new bus with the settings and kernel filters
    ``bus`` was opened with by :func:`open_bus` (raising :class:`BusError` as it does), or
    None for a bus :func:`open_bus` did not open (tests' virtual and fake buses)."""
    recipe = _OPENED.get(bus)
    if recipe is None:
        return None
    return functools.partial(_reopen, *recipe)


def _reopen(settings: BusSettings, rx_ids: tuple[int, ...],
            filters: Iterable[Mapping[str, Any]] | None = None, fd: bool = False) -> can.BusABC:
    if settings.interface == "socketcan":
        # python-can logs an ERROR of its own for a missing device: ask the kernel first,
        # so retrying every half second while the interface is gone stays quiet
        try:
            socket.if_nametoindex(settings.channel)
        except OSError as exc:
            raise BusError(f"bus socketcan:{settings.channel}: expected the interface to "
                           f"exist, but got {exc.strerror or exc}") from exc
    return open_bus(settings, rx_ids, filters=filters, fd=fd)
