"""``bevhil fault``: apply, clear and list faults of a running plant (its control socket).

The plant serves the socket when started with ``--fault-socket PATH`` or
``faults.control_socket`` in its config (docs/faults.md):

    bevhil fault --socket /run/bevhil/bench/faults.sock apply stuck message=BatteryStatus \\
        signal=SOC value=50 duration=2
    bevhil fault --socket /run/bevhil/bench/faults.sock list
    bevhil fault --socket /run/bevhil/bench/faults.sock clear 3
    bevhil fault kinds
"""

from __future__ import annotations

import argparse
import json


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> argparse.ArgumentParser:
    p = sub.add_parser("fault", help="apply, clear and list faults of a running plant",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--socket", default=None, metavar="PATH",
                   help="the plant's fault control socket (--fault-socket of bevhil run)")
    p.add_argument("--json", action="store_true", help="print the reply as JSON")
    ops = p.add_subparsers(dest="op", metavar="OP", required=True,
                           help="apply, clear, list or kinds")
    a = ops.add_parser("apply", help="apply a fault: KIND then KEY=VALUE pairs")
    a.add_argument("kind", help="fault kind (bevhil fault kinds)")
    a.add_argument("params", nargs="*", metavar="KEY=VALUE",
                   help="its keys: message=, signal=, value=, duration= (s), at= (s) ...")
    c = ops.add_parser("clear", help="clear a fault by id, or all")
    c.add_argument("id", help="the id apply printed, or 'all'")
    ops.add_parser("list", help="every fault of the run: kind, target, start, end")
    ops.add_parser("kinds", help="the fault kinds and their keys (no plant needed)")
    return p


def _value(text: str) -> int | float | str:
    """A KEY=VALUE value: a number when it reads as one (0x.. too), else the text."""
    try:
        return int(text, 0)
    except ValueError:
        pass
    try:
        return float(text)
    except ValueError:
        return text


def _spec(kind: str, pairs: list[str]) -> dict:
    from bevhil.errors import ConfigError

    spec: dict = {"kind": kind}
    for item in pairs:
        key, eq, val = item.partition("=")
        if not eq or not key:
            raise ConfigError(f"fault apply: expected KEY=VALUE, but got {item!r}")
        spec[key] = _value(val)
    return spec


def run(args: argparse.Namespace) -> int:
    from bevhil.errors import ConfigError
    from bevhil.faults.server import request
    from bevhil.faults.spec import KINDS

    if args.op == "kinds":
        for k in KINDS.values():
            keys = " ".join(f"{p.name}=" for p in k.params)
            target = {"signal": "message= signal=", "message": "message=", "rx": "message=",
                      "plant": ""}[k.target]
            print(f"{k.name:17s} {(target + ' ' + keys).strip():40s} {k.doc}")
        return 0
    if not args.socket:
        raise ConfigError("--socket: expected the plant's fault control socket path, but "
                          "none was given")
    if args.op == "apply":
        reply = request(args.socket, {"op": "apply", "fault": _spec(args.kind, args.params)})
        print(json.dumps(reply) if args.json else f"fault {reply['id']} applied")
    elif args.op == "clear":
        if args.id == "all":
            reply = request(args.socket, {"op": "clear_all"})
        else:
            try:
                fid = int(args.id)
            except ValueError:
                raise ConfigError(f"fault clear: expected a fault id or 'all', but got "
                                  f"{args.id!r}") from None
            reply = request(args.socket, {"op": "clear", "id": fid})
        print(json.dumps(reply) if args.json else "cleared")
    else:
        reply = request(args.socket, {"op": "list"})
        if args.json:
            print(json.dumps(reply["faults"], indent=1))
        else:
            for f in reply["faults"]:
                on = "-" if f["applied_s"] is None else f"{f['applied_s']:.3f}"
                off = "-" if f["ended_s"] is None else f"{f['ended_s']:.3f}"
                print(f"{f['id']:4d} {f['kind']:15s} {f['target']:28s} {on:>9s} {off:>9s} "
                      f"{f['end'] or 'active'}")
    return 0
