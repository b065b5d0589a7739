"""``bevhil vcan-run [--interfaces vcan0,vcan1] [--timeout S] [--mem 2G] -- CMD ...``.

Runs CMD with SocketCAN vcan interfaces up: natively where the kernel has vcan,
else inside user-mode Linux. The same as ``scripts/vcan-run``; see docs/vcan.md.
"""

from __future__ import annotations

import argparse
import sys

from bevhil.vcan import runner


def add_parser(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> argparse.ArgumentParser:
    parser = subparsers.add_parser(
        "vcan-run",
        help="run a command with vcan interfaces up (natively or in user-mode Linux)",
        description=runner.build_parser().description,
        epilog=runner.build_parser().epilog,
    )
    return runner.add_arguments(parser)


def run(args: argparse.Namespace) -> int:
    # Harness failures exit 125, not the dispatcher's 2, so that they cannot be
    # mistaken for an exit status of CMD (pytest exits 2 when interrupted).
    try:
        return runner.run(runner.options_from_args(args))
    except runner.VcanHarnessError as exc:
        if getattr(args, "debug", False):
            raise
        print(f"error: {exc}", file=sys.stderr)
        return runner.EXIT_HARNESS
