"""The ``cospace`` command line: one console script with subcommands.

Each subcommand lives in its own module exposing ``register(subparsers)``; this package is the
composition root of the project and the only part of ``server`` that may import ``sim_backend``
(the planner core and the daemon never do).
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

SUBCOMMAND_MODULES = (
    "cospace.server.cli.cell_cmd",
    "cospace.server.cli.bench_cmd",
    "cospace.server.cli.protocol_cmd",
    "cospace.server.cli.client_cmd",
    "cospace.server.cli.serve_cmd",
    "cospace.server.cli.demo_cmd",
    "cospace.server.cli.verify_cmd",
    "cospace.server.cli.sim_cmd",
)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every available subcommand registered."""
    parser = argparse.ArgumentParser(
        prog="cospace",
        description="On-line collision avoidance planner for PTP-command arms sharing a workspace.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in SUBCOMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as err:
            if err.name == name:
                continue  # subcommand not built yet
            raise
        module.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``cospace`` console script; returns the process exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    result: int = args.func(args)
    return result


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
