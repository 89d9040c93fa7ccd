"""EdgeNav-QE: emulate LAM variants on Jetson Orin, export them, and run ObjectNav.

One subcommand per module, found through a registry.

Each command module in ``edgenav.commands`` exposes ``register(subparsers)``, which adds its
parser and sets ``func``. Bad input (``EdgeNavError`` / ``EmuError``, or an argparse error) is
one line on stderr and exit status 2; ``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from edgenav.errors import EdgeNavError
from orin_emu.errors import EmuError

# Subcommand name -> module in edgenav.commands. Modules are imported lazily so that
# `edgenav env ...` does not pay for importing torch and onnx.
COMMANDS: dict[str, str] = {
    "emulate": "emulate",
    "calibrate": "calibrate",
    "env": "env",
    "export": "export",
    "train": "train",
    "eval": "eval",
    "profile": "profile",
    "sweep": "sweep",
}


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # argparse's own errors: one line, exit 2
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser(argv: list[str]) -> argparse.ArgumentParser:
    parser = _Parser(prog="edgenav", description=__doc__.splitlines()[0])
    parser.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    wanted = next((a for a in argv if a in COMMANDS), None)
    for name, module in COMMANDS.items():
        if wanted is None or name == wanted:
            importlib.import_module(f"edgenav.commands.{module}").register(sub)
        else:
            sub.add_parser(name, help=f"see `edgenav {name} --help`")
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    debug = "--debug" in argv
    try:
        args = build_parser(argv).parse_args(argv)
        return int(args.func(args) or 0)
    except (EdgeNavError, EmuError) as err:
        if debug:
            raise
        print(f"edgenav: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
