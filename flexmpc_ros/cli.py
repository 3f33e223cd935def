"""The ``flexmpc`` command line: one sub-command per module in :mod:`flexmpc_ros.commands`.

Each command module defines ``HELP`` (one line), ``add_arguments(parser)`` and ``run(args) -> int``.
Modules are imported only when their command runs, so ``flexmpc model`` never imports rclpy.
"""
from __future__ import annotations

import argparse
import importlib
import sys

COMMANDS = {
    "model": "flexmpc_ros.commands.model",
    "impulse": "flexmpc_ros.commands.impulse",
    "simulate": "flexmpc_ros.commands.simulate",
    "inspect": "flexmpc_ros.commands.inspect",
    "compare": "flexmpc_ros.commands.compare",
    "run": "flexmpc_ros.commands.run",
    "replay": "flexmpc_ros.commands.replay",
    "reproduce": "flexmpc_ros.commands.reproduce",
    "sweep": "flexmpc_ros.commands.sweep",
    "bench": "flexmpc_ros.commands.bench",
    "demo": "flexmpc_ros.commands.demo",
}


class _Parser(argparse.ArgumentParser):
    """ArgumentParser whose errors are one line on stderr and exit status 2."""

    def error(self, message: str):  # noqa: D401 - argparse API
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    parser = _Parser(prog="flexmpc", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    for name, modname in COMMANDS.items():
        if only is not None and name != only:
            # keep the listing complete without importing every module
            sub.add_parser(name, help=f"see `flexmpc {name} --help`")
            continue
        mod = importlib.import_module(modname)
        p = sub.add_parser(name, help=mod.HELP, description=mod.HELP)
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    only = argv[0] if argv and argv[0] in COMMANDS else None
    if only is None:
        parser = build_parser(only="__none__")
    else:
        parser = build_parser(only=only)
    args = parser.parse_args(argv)
    return int(args._run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
