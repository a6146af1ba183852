"""The cells and scenarios cospace ships, found through the installed package.

``cells/<name>.toml`` are cell files (``docs/design.md``, "Cells"), ``scenarios/<name>.toml``
scenario files (``docs/scenarios.md``).  They are package data of ``cospace.deploy`` and are
located with :mod:`importlib.resources`, so they are found the same way from a checkout (editable
install) and from an installed wheel, whatever the working directory.  This is the one module
that names them; everything else asks it (:data:`PAPER_CELL`, :func:`cell_file`,
:func:`scenario_file`).

A user names a shipped cell by its name (``paper``) wherever a cell file is asked for
(``--cell paper``, ``cell = "paper"`` in a scenario file); a path to a file of their own works
the same way.
"""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path

__all__ = [
    "PAPER_CELL",
    "UnknownShippedFile",
    "cell_file",
    "cells_dir",
    "scenario_file",
    "scenarios_dir",
    "shipped_cells",
    "shipped_scenarios",
]

SUFFIX = ".toml"


class UnknownShippedFile(FileNotFoundError):
    """A name that is neither an existing file nor a shipped cell or scenario."""


def _data_dir(name: str) -> Path:
    root = files(__name__) / name
    if not isinstance(root, Path):  # pragma: no cover - only for a zipped install
        raise RuntimeError(f"cospace.deploy/{name} is not on the file system ({root!r})")
    return root


def cells_dir() -> Path:
    """The folder of the shipped cell files."""
    return _data_dir("cells")


def scenarios_dir() -> Path:
    """The folder of the shipped scenario files."""
    return _data_dir("scenarios")


def shipped_cells() -> tuple[str, ...]:
    """Names of the shipped cells (``paper``, ``ur_pair``, ...), sorted."""
    return tuple(sorted(p.stem for p in cells_dir().glob(f"*{SUFFIX}")))


def shipped_scenarios() -> tuple[str, ...]:
    """Names of the shipped scenarios (``candy_serving``, ...), sorted."""
    return tuple(sorted(p.stem for p in scenarios_dir().glob(f"*{SUFFIX}")))


def _resolve(arg: str | Path, folder: Path, names: tuple[str, ...], kind: str) -> Path:
    path = Path(arg)
    if path.is_file():
        return path
    name = path.name[: -len(SUFFIX)] if path.name.endswith(SUFFIX) else path.name
    if str(path) in (name, name + SUFFIX) and name in names:
        return folder / f"{name}{SUFFIX}"
    raise UnknownShippedFile(
        f"{arg}: no such {kind} file, and no shipped {kind} of that name "
        f"(shipped: {', '.join(names)})"
    )


def cell_file(arg: str | Path) -> Path:
    """The cell file ``arg`` names: an existing file, or a shipped cell's name (``paper``).

    Raises :class:`UnknownShippedFile` (a ``FileNotFoundError``) naming the shipped cells when
    it is neither.
    """
    return _resolve(arg, cells_dir(), shipped_cells(), "cell")


def scenario_file(arg: str | Path) -> Path:
    """The scenario file ``arg`` names: an existing file, or a shipped scenario's name."""
    return _resolve(arg, scenarios_dir(), shipped_scenarios(), "scenario")


PAPER_CELL: Path = cells_dir() / f"paper{SUFFIX}"
"""The paper's cell (HP3J + UPJ, bases 500 mm apart): the default of every command."""
