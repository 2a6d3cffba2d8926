"""The ``aero-rt`` command line: one console script, one subcommand per job.

Each subcommand lives in :mod:`aero_rt.commands` as a module with ``HELP`` (one line),
``add_arguments(parser)`` and ``run(args) -> int``; modules import their heavy
dependencies inside ``run`` so that ``aero-rt design`` never loads zmq or rerun.
Errors of the project's families, and argparse's own (an option's value refused by its
``type=``, :mod:`aero_rt.runtime.arguments`), print one line naming the input and what was expected,
exit code 2, no traceback unless ``--debug``.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import typing
from collections.abc import Sequence

__all__ = ["COMMANDS", "main"]

#: subcommand name -> module under aero_rt.commands
COMMANDS: dict[str, str] = {
    "design": "design",
    "run": "run",
    "bench": "bench",
    "report": "report",
    "campaign": "campaign",
    "view": "view",
    "inject": "inject",
    "keys": "keys",
    "emulate": "emulate",
    "export": "export",
    "identify": "identify",
    "plot": "plot",
}


def _user_errors() -> tuple[type[BaseException], ...]:
    from aero_rt.drivers.errors import DriverError
    from aero_rt.model.config import ConfigError
    from aero_rt.model.plant import ModelError
    from aero_rt.runtime.errors import AeroRtError

    families: list[type[BaseException]] = [AeroRtError, ConfigError, ModelError, DriverError]
    try:
        from aero_rt.controllers.errors import DesignError

        families.append(DesignError)
    except ImportError:  # pragma: no cover - during bootstrap only
        pass
    return tuple(families)


class _Parser(argparse.ArgumentParser):
    """An argument parser whose usage errors are one line (``aero-rt run: error: ...``),
    exit code 2; ``--help`` still prints the usage."""

    #: the subcommands' parsers by name (on the top-level parser)
    commands: dict[str, argparse.ArgumentParser]

    def error(self, message: str) -> typing.NoReturn:
        self.exit(2, f"{self.prog}: error: {' '.join(message.split())}\n")


def build_parser() -> _Parser:
    from importlib.metadata import version

    parser = _Parser(
        prog="aero-rt", allow_abbrev=False,
        description="DNRC controller service for the Quanser AERO: "
                    + ", ".join(COMMANDS) + ".",
    )
    parser.add_argument("--version", action="version", version=f"aero-rt {version('aero-rt')}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    parser.commands = {}
    for name, module_name in COMMANDS.items():
        module = importlib.import_module(f"aero_rt.commands.{module_name}")
        p = sub.add_parser(name, help=module.HELP, description=module.HELP, allow_abbrev=False)
        p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                       help="show tracebacks on errors")
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
        parser.commands[name] = p
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    try:
        args, extra = parser.parse_known_args(argv)
        if extra:  # named by the subcommand's parser: ``aero-rt run: error: ...``
            parser.commands.get(getattr(args, "command", None) or "", parser).error(
                f"unrecognized arguments: {' '.join(extra)}")
    except SystemExit as exc:  # --help, or a usage error already printed in one line
        return exc.code if isinstance(exc.code, int) else 2
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    try:
        return int(args._run(args) or 0)
    except _user_errors() as exc:
        if getattr(args, "debug", False):
            raise
        print(f"aero-rt {args.command}: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"aero-rt {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
