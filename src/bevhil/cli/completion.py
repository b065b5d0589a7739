"""``bevhil completion SHELL``: print a tab-completion script for bash, zsh or tcsh.

Generated from bevhil's own argument parser by shtab, so it knows every command, option
and choice (scenarios, interfaces' flags, shipped config names), and completes file names
where a command takes a file. Nothing runs at TAB time: the script is static.

  bash: bevhil completion bash > ~/.local/share/bash-completion/completions/bevhil
  zsh:  bevhil completion zsh > "${fpath[1]}/_bevhil"
  tcsh: bevhil completion tcsh > ~/.bevhil.tcsh; then source ~/.bevhil.tcsh in ~/.tcshrc
"""

from __future__ import annotations

import argparse

SHELLS = ("bash", "zsh", "tcsh")

# option -> what it takes (shtab completes files or folders)
_FILES = {"--config", "--mapping", "--dbc", "--json", "--out", "--plot", "--example-config",
          "--linux-uml", "-o"}
_DIRS = {"--record", "--record-in", "--prefix", "--venv"}
_POSITIONAL_FILES = {"capture", "dbc"}


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> argparse.ArgumentParser:
    p = sub.add_parser("completion", help="print a shell tab-completion script",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("shell", choices=SHELLS, metavar="SHELL",
                   help=f"the shell to complete in: {', '.join(SHELLS)}")
    return p


def _preamble() -> dict[str, str]:
    """bash functions completing the shipped names (and files): ``--config``, sweep specs."""
    from bevhil.config.shipped import CONFIG_NAMES, SPEC_NAMES

    def fn(name, words, files=True):
        return (f'{name}() {{ compgen -W "{" ".join(words)}" -- "$1"; '
                + ('compgen -f -- "$1"; ' if files else "") + "}\n")

    return {"bash": fn("_shtab_bevhil_configs", CONFIG_NAMES)
            + fn("_shtab_bevhil_specs", SPEC_NAMES)
            + fn("_shtab_bevhil_shipped", CONFIG_NAMES + SPEC_NAMES, files=False)}


def _annotate(parser: argparse.ArgumentParser) -> None:
    """Mark the arguments that take files or folders, in every (sub)parser."""
    import shtab

    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for child in action.choices.values():
                _annotate(child)
            continue
        if action.choices:
            continue
        opts = set(action.option_strings)
        shipped = {"--config": "_shtab_bevhil_configs", "file": "_shtab_bevhil_configs",
                   "spec": "_shtab_bevhil_specs",
                   "name": "_shtab_bevhil_shipped"}.get(
            "--config" if "--config" in opts else (action.dest if not opts else ""))
        if shipped:
            # shtab reads this attribute it adds to argparse's actions (untyped by design)
            action.complete = {**shtab.FILE, "bash": shipped}  # type: ignore[attr-defined]
        elif opts & _DIRS or action.dest == "run_dir":
            action.complete = shtab.DIRECTORY  # type: ignore[attr-defined]
        elif opts & _FILES or (not opts and action.dest in _POSITIONAL_FILES):
            action.complete = shtab.FILE  # type: ignore[attr-defined]


def script(shell: str) -> str:
    """The completion script for ``shell``."""
    # shtab is needed only here: imported on use, so other commands do not pay for it
    import shtab

    from bevhil.cli import build_parser

    parser = build_parser()
    _annotate(parser)
    # the shell's entry, as shtab.complete picks it from a dict (its annotation says str only)
    return shtab.complete(parser, shell=shell, preamble=_preamble().get(shell, ""))


def run(args: argparse.Namespace) -> int:
    import sys

    sys.stdout.write(script(args.shell))
    return 0
