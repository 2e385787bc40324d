"""The ``cbf-marl`` command line.

Each sub-command lives in its own module under :mod:`cbf_marl.commands` and exposes
``add_parser(subparsers)`` (which registers its arguments and sets ``func``). Adding a command
is one module and one line in ``COMMANDS``.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from cbf_marl.commands import CLIError, Terminated, terminate_as_interrupt

#: sub-command modules, in the order ``--help`` lists them
COMMANDS = [
    "demo",
    "table",
    "figures",
    "animate",
    "bench",
    "train",
    "falsify",
]


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The parser of every command, or with ``only`` of that one command (``main`` does so when
    the command is named: the other command modules, and what they import, are not loaded)."""
    parser = argparse.ArgumentParser(
        prog="cbf-marl",
        description="Safe multi-agent navigation with CBF safety filters (Jankovic & Santillo).",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in COMMANDS if only is None else [only]:
        try:
            mod = importlib.import_module(f"cbf_marl.commands.{name}")
        except ModuleNotFoundError as exc:  # a command whose module is not written yet
            if exc.name == f"cbf_marl.commands.{name}":
                continue
            raise
        mod.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(argv[0] if argv and argv[0] in COMMANDS else None)
    args = parser.parse_args(argv)
    try:
        with terminate_as_interrupt():  # SIGTERM / SIGHUP: as Ctrl-C, workers ended
            rc = args.func(args)
    except (CLIError, ValueError, FileNotFoundError) as exc:
        print(f"cbf-marl {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except Terminated as exc:
        print(f"cbf-marl {args.command}: {exc}; finished work is kept", file=sys.stderr)
        return 128 + exc.signum
    except KeyboardInterrupt:
        print(f"cbf-marl {args.command}: interrupted", file=sys.stderr)
        return 130
    return int(rc or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
