"""Where mepfrnn reads and where it writes: one rule for the whole package.

**Read (shipped, read-only).** The worlds, recipes and checkpoints that come with mepfrnn:
in an installed wheel they are package data under ``mepfrnn/shipped/`` (found through
:mod:`importlib.resources`); in a clone of the repository they are its top-level ``worlds/``
and ``recipes/`` folders and ``checkpoints/equal-budget/`` (the runs of
``recipes/equal-budget.json``, trained where they lie so that ``--resume`` continues them).
:func:`shipped` gives either.

**Write (yours).** Everything mepfrnn makes (simulated data, results, training runs, new
checkpoints, imported or uploaded worlds, lab job logs) goes under the *work root*, the current
folder: the defaults are relative (``data/``, ``results/``, ``runs/``, ``checkpoints/``,
``worlds/``) and every command takes options to put them elsewhere. Change the root by running
from another folder. Never inside the installed package: :func:`work_root` refuses it.

In a clone run from its own folder the two coincide (``./worlds`` is both; the shipped
checkpoints lie inside ``./checkpoints``), which is how the repository has always worked.
"""

from __future__ import annotations

import importlib.resources
from pathlib import Path
from typing import Literal

from mepfrnn.errors import MepfrnnError

Shipped = Literal["worlds", "recipes", "checkpoints"]

#: The installed package's folder (mepfrnn/), and the repository around it in a clone.
PACKAGE_DIR = Path(__file__).resolve().parent
REPO_DIR = PACKAGE_DIR.parent
#: Where a clone keeps each shipped folder (the wheel maps them so in pyproject.toml).
IN_CLONE: dict[str, Path] = {
    "worlds": Path("worlds"),
    "recipes": Path("recipes"),
    "checkpoints": Path("checkpoints") / "equal-budget",
}


def shipped(name: Shipped) -> Path:
    """The folder of shipped ``name`` (read it, never write into it)."""
    data = importlib.resources.files("mepfrnn") / "shipped" / name
    if isinstance(data, Path) and data.is_dir():  # installed on a file system (pip's way)
        return data
    return REPO_DIR / IN_CLONE[name]  # a clone of the repository (or an editable install of one)


def is_installed() -> bool:
    """True when running from an installed wheel (not from a clone)."""
    return shipped("worlds") != REPO_DIR / "worlds"


def work_root() -> Path:
    """The folder everything mepfrnn writes goes under: the current one (see the module
    docstring), refused when it lies inside the installed package."""
    here = Path.cwd()
    if is_installed() and (here == PACKAGE_DIR or PACKAGE_DIR in here.parents):
        raise MepfrnnError(
            f"the current folder {here} is inside the installed mepfrnn package: run from "
            "another folder (mepfrnn never writes into its own installation)"
        )
    return Path(".")


def work_path(*parts: str) -> Path:
    """``ROOT/parts``: where mepfrnn writes, e.g. ``work_path("data")``."""
    return work_root().joinpath(*parts)


def user_or_shipped(name: Shipped) -> Path:
    """The work root's ``name`` folder when it exists, else the shipped one: what commands read
    by default (your own checkpoints when you have them, the shipped ones otherwise). A
    clone's own folder holds the shipped one, so there it is the shipped one."""
    mine = work_path(name)
    if mine.is_dir() and mine.resolve() != (REPO_DIR / name).resolve():
        return mine
    return shipped(name)
