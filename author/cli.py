"""The `shiftfeel` command line: one module per subcommand, each with `add_parser` and `run`.

Subcommand modules keep their imports light at module level (no JAX) so `shiftfeel --help` is fast.
The `rig` command is the edge runtime's own entry point: it is loaded here by name only, so the
author side never calls runtime code (they meet over Zenoh and the profile file format).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import logging
import os
import sys
import traceback
from collections.abc import Sequence
from typing import NoReturn

from physics.errors import UserError

COMMANDS: dict[str, str] = {
    "simulate": "author.commands.simulate",
    "params": "author.commands.params",
    "validate": "author.commands.validate",
    "diff": "author.commands.diff",
    "new": "author.commands.new",
    "push": "author.commands.push",
    "rigs": "author.commands.rigs",
    "set": "author.commands.set",
    "record": "author.commands.record",
    "estop": "author.commands.estop",
    "reset": "author.commands.reset",
    "rig": "runtime.rig_cli",
    "demo": "author.commands.demo",
    "fit": "author.commands.fit",
    "study": "author.commands.study",
    "author": "author.commands.author",
}


class _Parser(argparse.ArgumentParser):
    """argparse with the project's error form: one line `error: ...` naming the command, exit 2 (usage)."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"error: {self.prog}: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="shiftfeel", description="Design, fit and render manual gear shift feels.")
    parser.add_argument("--debug", action="store_true", help="show tracebacks of errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, module in COMMANDS.items():
        importlib.import_module(module).add_parser(sub, name)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run one command (in-process: the tests call it); its exit status."""
    return _dispatch(argv)[0]


def entry() -> None:
    """The `shiftfeel` program: run the command named by `sys.argv`, then exit. A command module that sets
    `EXIT_WITHOUT_TEARDOWN` has closed all it opened when its `run` returns; its process ends with `os._exit`
    once the logs and standard streams are flushed, without the interpreter's teardown (0.5-1.4 s with JAX
    loaded, `shiftfeel rig`'s exit after a fault cannot spare it)."""
    code, module = _dispatch(None)
    if not getattr(module, "EXIT_WITHOUT_TEARDOWN", False):
        sys.exit(code)
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(OSError, ValueError):  # a closed pipe: nothing left to write
            stream.flush()
    os._exit(code)


def _dispatch(argv: Sequence[str] | None) -> tuple[int, object]:
    parser = build_parser()
    args = parser.parse_args(argv)
    module = importlib.import_module(COMMANDS[args.command])
    return _run(module, args), module


def _run(module: object, args: argparse.Namespace) -> int:
    try:
        return int(module.run(args) or 0)
    except UserError as e:
        if args.debug:
            traceback.print_exc()
        for line in str(e).splitlines() or [type(e).__name__]:
            print(f"error: {line}", file=sys.stderr)
        return usage_exit_code(e)
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0


def usage_exit_code(e: UserError) -> int:
    """The exit status of a user error: 2 (usage) for an error that names an option first (`--seconds 20: ...`,
    the project's form for a bad option value or combination), else the error's own `exit_code`."""
    return 2 if e.exit_code == 1 and str(e).startswith("-") else e.exit_code


if __name__ == "__main__":
    entry()
