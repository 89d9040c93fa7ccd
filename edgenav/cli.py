"""EdgeNav-QE: emulate LAM variants on Jetson Orin, export them, and run ObjectNav.

One subcommand per module, found through a registry.

Each command module in ``edgenav.commands`` exposes ``register(subparsers)``, which adds its
parser and sets ``func``. Bad input (``EdgeNavError`` / ``EmuError``, or an argparse error) is
one line on stderr and exit status 2; ``--debug`` shows the traceback instead. So is a failed
write (an OSError: a full disk, a folder that cannot be written, stdout on /dev/full), named by
its file (``<stdout>`` for the output itself); a closed pipe (``| head``) exits quietly with
the status of a process killed by SIGPIPE, as Unix tools do. A warning about damage that was
repaired (``EmuWarning`` / ``EdgeNavWarning``: a cache entry rebuilt) is one line too.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import signal
import sys
import warnings
from collections.abc import Iterator
from contextlib import contextmanager

from edgenav.errors import EdgeNavError, EdgeNavWarning
from orin_emu.errors import EmuError, EmuWarning

DISTRIBUTION = "edgenav-qe"  # pyproject.toml [project] name
EXIT_PIPE = 128 + signal.SIGPIPE  # what a shell reports for a process killed by SIGPIPE
# Subcommand name -> module in edgenav.commands. Modules are imported lazily so that
# `edgenav env ...` does not pay for importing torch and onnx.
COMMANDS: dict[str, str] = {
    "emulate": "emulate",
    "compare": "compare",
    "calibrate": "calibrate",
    "env": "env",
    "export": "export",
    "train": "train",
    "eval": "eval",
    "profile": "profile",
    "sweep": "sweep",
    "check": "check",
}


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # argparse's own errors: one line, exit 2
        self.exit(2, f"{self.prog}: error: {message}\n")

    def _get_values(self, action, arg_strings):
        # Python 3.11's argparse strips a lone '--' from `--seed=--` and hands the option an
        # empty list, past its type check; a one-value option must get one value.
        if action.nargs is None and arg_strings == ["--"]:
            self.error(f"argument {'/'.join(action.option_strings)}: expected one value")
        return super()._get_values(action, arg_strings)


def _version() -> str:
    """The installed distribution's version (pyproject.toml is the one place it is written)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(DISTRIBUTION)
    except PackageNotFoundError:  # a source tree that was never installed
        return "unknown (not installed)"


def build_parser(argv: list[str]) -> argparse.ArgumentParser:
    parser = _Parser(prog="edgenav", description=__doc__.splitlines()[0])
    parser.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    parser.add_argument(
        "--version", action="version", version=f"%(prog)s {_version()}", help="print the version"
    )
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    wanted = next((a for a in argv if a in COMMANDS), None)
    for name, module in COMMANDS.items():
        if wanted is None or name == wanted:
            importlib.import_module(f"edgenav.commands.{module}").register(sub)
        else:
            sub.add_parser(name, help=f"see `edgenav {name} --help`")
    return parser


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    if issubclass(category, EmuWarning | EdgeNavWarning):
        print(f"edgenav: warning: {message}", file=sys.stderr)
    else:
        _SHOW_WARNING(message, category, filename, lineno, file, line)


_SHOW_WARNING = warnings.showwarning


def _release_stdout() -> None:
    """If stdout cannot take what is buffered, point it at /dev/null, so that the exit's own
    flush does not print a second error."""
    try:
        sys.stdout.flush()
    except OSError:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())


def _describe(err: Exception) -> str:
    if isinstance(err, OSError):  # a write without a file name is the output (stdout) itself
        return f"{err.filename or '<stdout>'}: {err.strerror or err}"
    return str(err)


@contextmanager
def _show_debug(on: bool) -> Iterator[None]:
    """--debug: the ``edgenav`` logger's DEBUG records on stderr while this command runs (the
    handler leaves with it: a caller's later stderr, e.g. pytest's capture, is not this one)."""
    if not on:
        yield
        return
    log = logging.getLogger("edgenav")
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("edgenav: debug: %(message)s"))
    level = log.level
    log.addHandler(handler)
    log.setLevel(logging.DEBUG)
    try:
        yield
    finally:
        log.removeHandler(handler)
        log.setLevel(level)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    debug = "--debug" in argv
    with _show_debug(debug), warnings.catch_warnings():
        warnings.showwarning = _show_warning
        try:
            args = build_parser(argv).parse_args(argv)
            code = int(args.func(args) or 0)
            sys.stdout.flush()  # a full disk or a closed pipe shows here, not at exit
            return code
        except BrokenPipeError:
            _release_stdout()
            return EXIT_PIPE
        except (EdgeNavError, EmuError, OSError) as err:
            if debug:
                raise
            print(f"edgenav: error: {_describe(err)}", file=sys.stderr)
            _release_stdout()
            return 2


if __name__ == "__main__":
    sys.exit(main())
