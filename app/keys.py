"""Keyboard shortcuts of the Lab tab.

viser sends no key events to the server, so the page gets a small key handler of its own: an
HTML element whose image ``onload`` installs one ``keydown`` listener on the document (once per
page). A key clicks the on-screen button it stands for, found by its label, so the server sees
an ordinary click and every shortcut does exactly what its button does. Keys typed into a text
or number field, and keys with Ctrl, Alt or Meta, are left alone.
"""

from __future__ import annotations

import html
import json
from collections.abc import Mapping

#: A 1x1 transparent GIF: the image whose load event installs the handler.
_PIXEL = "data:image/gif;base64,R0lGODlhAQABAIAAAAAAAP///yH5BAEAAAAALAAAAAABAAEAAAIBRAA7"

_HANDLER = """(function (shortcuts) {
  if (window.__mepfrnnKeys) { window.__mepfrnnKeys = shortcuts; return; }
  window.__mepfrnnKeys = shortcuts;
  document.addEventListener("keydown", function (event) {
    var target = event.target, key = event.key;
    if (event.ctrlKey || event.altKey || event.metaKey) return;
    if (event.repeat && key === " ") return;  // holding space must not flicker play/pause
    if (target && target.isContentEditable) return;
    if (target && /^(INPUT|TEXTAREA|SELECT)$/.test(target.tagName)) return;
    var labels = window.__mepfrnnKeys[key.length === 1 ? key.toLowerCase() : key];
    if (!labels) return;
    var buttons = document.querySelectorAll("button");
    for (var i = 0; i < buttons.length; i++) {
      if (labels.indexOf(buttons[i].textContent.trim()) >= 0 && !buttons[i].disabled) {
        event.preventDefault();
        buttons[i].click();
        return;
      }
    }
  });
})(%s)"""


def shortcuts_html(shortcuts: Mapping[str, tuple[str, ...]], hint: str) -> str:
    """The HTML that installs ``shortcuts`` (a key as ``KeyboardEvent.key``, lower case for
    letters and " " for space -> the labels of the button it clicks, the first one found on
    the page) and shows ``hint`` to the user."""
    script = _HANDLER % json.dumps({key: list(labels) for key, labels in shortcuts.items()})
    return (
        f'<img src="{_PIXEL}" alt="" width="1" height="1" style="position:absolute" '
        f'onload="{html.escape(script, quote=True)}">'
        f"<small>{html.escape(hint)}</small>"
    )
