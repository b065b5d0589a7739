"""Bus settings layering (CLI > env > config [bus] > python-can config files) and opening."""

from __future__ import annotations

import socket
import uuid

import can
import pytest

from bevhil.canio.bus import bus_kwargs, open_bus, resolve_bus_settings
from bevhil.config.schema import Bus
from bevhil.errors import BusError

CFG = Bus(interface="socketcan", channel="can0", bitrate=250000)
FILE = {"interface": "pcan", "channel": "PCAN_USBBUS1", "bitrate": "125000"}
ENV = {"CAN_INTERFACE": "virtual", "CAN_CHANNEL": "envchan", "CAN_BITRATE": "1000000"}


def test_cli_over_env_over_config_over_file():
    s = resolve_bus_settings({"interface": "kvaser", "channel": None, "bitrate": None},
                             CFG, ENV, FILE)
    assert (s.interface, s.channel, s.bitrate) == ("kvaser", "envchan", 1000000)
    assert dict(s.sources) == {"interface": "cli", "channel": "env", "bitrate": "env"}


def test_config_over_file():
    s = resolve_bus_settings({}, CFG, {}, FILE)
    assert (s.interface, s.channel, s.bitrate) == ("socketcan", "can0", 250000)
    assert s.source("channel") == "config"


def test_file_layer_when_nothing_else():
    s = resolve_bus_settings({}, Bus(), {}, FILE)
    # the schema always gives a bitrate (500000): config wins over the file for it
    assert (s.interface, s.channel, s.bitrate) == ("pcan", "PCAN_USBBUS1", 500000)
    assert dict(s.sources) == {"interface": "can.conf", "channel": "can.conf",
                               "bitrate": "config"}


def test_missing_channel_is_an_error():
    with pytest.raises(BusError) as exc:
        resolve_bus_settings({"interface": "virtual"}, Bus(), {}, {})
    assert str(exc.value) == ("bus channel: expected one from --channel, $CAN_CHANNEL, [bus] "
                              "channel in the config or python-can's config file, but none "
                              "is set")


def test_bad_bitrate_names_its_layer():
    with pytest.raises(BusError, match=r"^CAN_BITRATE: expected a bitrate in bit/s, "
                                       r"but got 'fast'$"):
        resolve_bus_settings({}, CFG, {"CAN_BITRATE": "fast"}, {})


def test_socketcan_gets_kernel_filters_others_unchanged():
    s = resolve_bus_settings({}, CFG, {}, {})
    kw = bus_kwargs(s, [0x180, 0x100, 0x100])
    assert kw == {"interface": "socketcan", "channel": "can0", "bitrate": 250000,
                  "can_filters": [{"can_id": 0x100, "can_mask": 0x7FF, "extended": False},
                                  {"can_id": 0x180, "can_mask": 0x7FF, "extended": False}]}
    v = resolve_bus_settings({"interface": "virtual", "channel": "x"}, Bus(), {}, {})
    assert bus_kwargs(v, [0x100]) == {"interface": "virtual", "channel": "x"}
    p = resolve_bus_settings({"interface": "pcan", "channel": "PCAN_USBBUS1"}, Bus(), {}, {})
    assert bus_kwargs(p, [0x100]) == {"interface": "pcan", "channel": "PCAN_USBBUS1",
                                      "bitrate": 500000}


def test_open_virtual_round_trip():
    ch = f"bevhil-bus-{uuid.uuid4().hex}"
    s = resolve_bus_settings({"interface": "virtual", "channel": ch}, Bus(), {}, {})
    with open_bus(s, [0x100]) as a, can.Bus(interface="virtual", channel=ch) as b:
        b.send(can.Message(arbitration_id=0x100, data=b"\x01", is_extended_id=False))
        got = a.recv(1.0)
    assert got is not None and got.arbitration_id == 0x100


def test_open_error_names_interface_and_channel():
    s = resolve_bus_settings({"interface": "nosuchiface", "channel": "chan7"}, Bus(), {}, {})
    with pytest.raises(BusError, match=r"^bus nosuchiface:chan7: expected to open the "
                                       r"interface, but got "):
        open_bus(s)


@pytest.mark.vcan
def test_socketcan_kernel_filters_pass_only_plant_ids():
    s = resolve_bus_settings({"interface": "socketcan", "channel": "vcan0"}, Bus(), {}, {})
    with open_bus(s, [0x100, 0x180]) as plant:
        with socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as raw:
            raw.bind(("vcan0",))
            import struct

            for cid in (0x123, 0x100, 0x555, 0x180, 0x101):
                raw.send(struct.pack("=IB3x8s", cid, 8, bytes(8)))
        got = []
        while (m := plant.recv(0.2)) is not None:
            got.append(m.arbitration_id)
    assert got == [0x100, 0x180]
