"""Argument types shared by the ``cospace`` subcommands (no heavy imports: the client uses it)."""

from __future__ import annotations

import argparse
from pathlib import Path

from cospace.deploy import PAPER_CELL, UnknownShippedFile, cell_file, scenario_file

__all__ = ["PAPER_CELL", "add_cell_option", "cell_argument", "scenario_argument"]

CELL_HELP = "cell file or shipped cell name (default: paper)"


def cell_argument(text: str) -> Path:
    """``--cell``: a cell file's path, or a shipped cell's name (``paper``, ``ur_pair``)."""
    try:
        return cell_file(text)
    except UnknownShippedFile as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def scenario_argument(text: str) -> Path:
    """A scenario file's path, or a shipped scenario's name (``candy_serving``)."""
    try:
        return scenario_file(text)
    except UnknownShippedFile as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def add_cell_option(parser: argparse.ArgumentParser, help: str = CELL_HELP) -> None:
    """``--cell FILE`` (a path or a shipped cell's name), default the paper's cell."""
    parser.add_argument("--cell", type=cell_argument, default=PAPER_CELL, metavar="FILE", help=help)
