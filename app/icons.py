"""Read the lab's viser icons before the first tab needs them.

viser reads an icon's SVG out of a zip of some 5 000 icons the first time it is used, opening
the zip anew each time: about 80 ms per icon here, 1.8 s of a first tab's construction for the
lab's two dozen. viser caches what it read (32 icons), so reading them once at server start
makes every tab's icons free. The names are taken from the lab's own source, so a new icon
is warmed without being listed twice.
"""

from __future__ import annotations

import re
from importlib import resources

import viser

# ``Icon.<NAME>`` in code, ``icon = "<NAME>"`` in a panel class (mepfrnn.lab.panels)
_ICON_NAME = re.compile(r"\bIcon\.([A-Z][A-Z0-9_]*)\b|\bicon = \"([A-Z][A-Z0-9_]*)\"")


def lab_icons() -> set[str]:
    """The ``viser.Icon`` names the lab's modules use."""
    names: set[str] = set()
    for entry in resources.files(__package__).iterdir():
        if entry.name.endswith(".py"):
            for match in _ICON_NAME.finditer(entry.read_text(encoding="utf-8")):
                names.add(match.group(1) or match.group(2))
    return names


def warm_icons() -> int:
    """Read every lab icon into viser's cache; the number read (0 when viser's reader moved)."""
    try:
        from viser._icons import svg_from_icon
    except ImportError:  # a later viser: nothing to warm, icons still work
        return 0
    read = 0
    for name in sorted(lab_icons()):
        try:
            svg_from_icon(getattr(viser.Icon, name))
        except KeyError:  # not an icon of this viser: the GUI reports it where it is used
            continue
        read += 1
    return read
