"""CAN I/O: bus settings and opening (any python-can interface), DBC loading and checks,
SeqpacketBus (python-can over an AF_UNIX pair of CAN frame records), PythonCanBridge (any
python-can bus behind the compiled loop)."""

from bevhil._lazy import lazy_exports

_EXPORTS = {
    "BusSettings": "bus", "resolve_bus_settings": "bus", "open_bus": "bus",
    "load_dbc": "dbc", "resolve_dbc_path": "dbcpath",
    "SeqpacketBus": "seqpacket", "socket_pair": "seqpacket",
    "PythonCanBridge": "bridge",
}
__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
