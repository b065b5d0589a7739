"""``bevhil fmu --config CFG -o model.fmu``: the plant as an FMI 2.0 co-simulation FMU."""

from __future__ import annotations

import argparse

from bevhil.fmi import TERRAINS


def add_parser(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "fmu",
        help="export the plant as an FMI 2.0 co-simulation FMU",
        description=(
            "Build an FMI 2.0 co-simulation FMU of the plant under CONFIG (pythonfmu): "
            "inputs torque/speed/pack-current request, mode, grade override, terrain clock; "
            "outputs every trace quantity; parameters the configuration's plant values with "
            "units. The FMU runs where Python has bevhil installed (docs/fmi.md)."),
    )
    p.add_argument("--config", metavar="CFG", default=None,
                   help="configuration TOML (default: the paper's car)")
    p.add_argument("-o", "--output", metavar="FMU", required=True, help="the .fmu to write")
    p.add_argument("--terrain", choices=TERRAINS, default="hard",
                   help="start value of the FMU's terrain parameter (grade table)")
    return p


def run(args: argparse.Namespace) -> int:
    from bevhil.cli import check_output_path
    from bevhil.fmi.export import build_fmu

    out = check_output_path("-o", args.output, (".fmu",))
    path = build_fmu(args.config, out, terrain=args.terrain)
    print(path)
    return 0
