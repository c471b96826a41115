"""The hook for extra panels (issue 7's symmetry/failure debugging and anything later).

An extension is one module that defines a :class:`Panel` subclass decorated with
:func:`register_panel` and is listed in ``PANEL_MODULES``. Each tab then builds one instance in
its own GUI tab and forwards the session's events to it *inside the same atomic batch* as the
main scene, so an extension's drawings never lag a step behind. A panel draws scene nodes
under ``/ext/<panel name>/`` (use :meth:`Panel.node`) and reaches what it may use through
one narrow :class:`PanelContext` (never the tab, the lab or its sibling panels):

* ``ctx.session`` (world, trajectory, tracks, ``seek``, ``new_trajectory``, ``frame()``),
* ``ctx.gui``, ``ctx.scene`` (viser's) and ``ctx.atomic()``; ``ctx.view`` (the main scene
  drawing, e.g. ``recolor_cloud``); ``ctx.player`` (the clock),
* ``ctx.notify(...)``, ``ctx.guarded(fn)`` (run a callback, notifying instead of raising) and
  ``ctx.resync()`` (bring the Lab tab's controls up to date after changing the session),
* ``ctx.catalogs`` (the server's shared worlds, checkpoints and training jobs).

Example::

    @register_panel
    class SymmetryPanel(Panel):
        title = "Symmetry"
        def build(self) -> None:
            self.readout = self.ctx.gui.add_markdown("...")
        def on_frame(self, frame: Frame) -> None:
            ...
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from contextlib import AbstractContextManager
from dataclasses import dataclass
from typing import Any, ClassVar

import viser

from mepfrnn.lab.catalog import CheckpointCatalog, WorldCatalog
from mepfrnn.lab.playback import Player
from mepfrnn.lab.scene import SceneView
from mepfrnn.lab.session import Frame, Session
from mepfrnn.lab.training import JobManager
from mepfrnn.world import World

#: Modules that register panels; adding an extension is one line here.
PANEL_MODULES: list[str] = [
    "mepfrnn.lab.symmetry_panel",
    "mepfrnn.lab.failures_panel",
    "mepfrnn.lab.editor_panel",
]


@dataclass(frozen=True)
class Catalogs:
    """What the server shares between tabs."""

    worlds: WorldCatalog
    checkpoints: CheckpointCatalog
    jobs: JobManager


@dataclass(frozen=True)
class PanelContext:
    """Everything a panel of one browser tab may use (see the module docstring)."""

    session: Session
    gui: viser.GuiApi
    scene: viser.SceneApi
    atomic: Callable[[], AbstractContextManager[Any]]
    view: SceneView
    player: Player
    catalogs: Catalogs
    notify: Callable[..., None]
    guarded: Callable[..., Any]
    resync: Callable[[], None]


_PANELS: list[type[Panel]] = []
_loaded = False


class Panel:
    """An extra GUI tab of a browser tab; override what you need."""

    title: ClassVar[str] = "Extra"
    icon: ClassVar[str | None] = None  # a viser icon name, e.g. "SEARCH"

    def __init__(self, ctx: PanelContext) -> None:
        self.ctx = ctx

    @property
    def name(self) -> str:
        return type(self).__name__.lower()

    def node(self, suffix: str) -> str:
        """A scene-node name owned by this panel."""
        return f"/ext/{self.name}/{suffix.lstrip('/')}"

    def build(self) -> None:
        """Add GUI elements (called inside this panel's GUI tab)."""

    def on_world(self, world: World) -> None:
        """A new world is shown (the scene was cleared, including ``/ext``)."""

    def on_slots(self) -> None:
        """Filter slots changed."""

    def on_frame(self, frame: Frame) -> None:
        """A new frame is shown; called inside the tab's atomic scene batch."""

    def close(self) -> None:
        """The browser tab closed: stop any threads of this panel."""


def register_panel(cls: type[Panel]) -> type[Panel]:
    """Class decorator: add a panel to every tab opened from now on."""
    if cls not in _PANELS:
        _PANELS.append(cls)
    return cls


def panel_classes() -> list[type[Panel]]:
    global _loaded
    if not _loaded:
        for module in PANEL_MODULES:
            importlib.import_module(module)
        _loaded = True
    return list(_PANELS)
