"""The ``mepfrnn`` command: one subcommand module per job in ``mepfrnn.commands``.

Each module in ``COMMANDS`` has ``register(subparsers)`` that adds its parser and sets
``func(args) -> int``. User errors (:class:`MepfrnnError`) print one line and exit with 2; any
other exception is an internal error: one line naming it and exit 1 (``MEPFRNN_DEBUG=1`` shows
the traceback instead).
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from typing import NoReturn

from mepfrnn.errors import MepfrnnError
from mepfrnn.paths import work_root

COMMANDS = [
    "worlds",
    "simulate",
    "train",
    "convergence",
    "failures",
    "serve",
    "evaluate",
    "sweep",
    "bench",
]


class _Parser(argparse.ArgumentParser):
    """argparse with its errors on one line (the usage is one ``--help`` away), exit 2."""

    def error(self, message: str) -> NoReturn:
        text = " ".join(message.split())
        self.exit(2, f"{self.prog}: error: {text} (see {self.prog} --help)\n")


def one_line(text: str) -> str:
    """``text`` as one line: every line break (all that ``str.splitlines`` knows: also \\x1c to
    \\x1e, \\x85, U+2028) and other unprintable character written as its escape, so a bad value
    quoted in a message is shown, not obeyed."""
    return "".join(c if c.isprintable() else ascii(c)[1:-1] for c in text)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="mepfrnn", description="Particle-filter localization: simulate, train, evaluate, serve"
    )
    subparsers = parser.add_subparsers(dest="command", required=True)
    for name in COMMANDS:
        importlib.import_module(f"mepfrnn.commands.{name}").register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        work_root()  # refuse to run (and write) inside the installed package
        return int(args.func(args) or 0)
    except MepfrnnError as error:
        print(f"mepfrnn: error: {one_line(str(error))}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # `mepfrnn worlds | head`: the reader left, nothing is wrong
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except KeyboardInterrupt:
        print("mepfrnn: interrupted", file=sys.stderr)
        return 130
    except Exception as error:  # the last line of defence: never a traceback
        if os.environ.get("MEPFRNN_DEBUG"):
            raise
        text = " ".join(str(error).split()) or "no message"
        print(
            f"mepfrnn: internal error: {type(error).__name__}: {text[:300]} "
            "(rerun with MEPFRNN_DEBUG=1 for the traceback)",
            file=sys.stderr,
        )
        return 1


if __name__ == "__main__":
    sys.exit(main())
