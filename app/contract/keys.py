"""The labelling page's keyboard: one ordered map, from which everything else is made.

- ``templates/label.html`` renders the answer and playback buttons (their
  ``aria-keyshortcuts``, key hint and text) and the help dialog's table from it, and
  hands it to ``static/label.js`` as JSON (``data-keys`` on ``#label-app``);
- ``static/label.js`` builds its keydown handler from that JSON;
- the table in ``docs/labelling.md`` is written from it by ``preflab keys docs``
  (``--check`` fails when the docs are stale).

Each entry is an action: a label choice (``app.contract.choices.CHOICES``; a test
keeps the map covering each) or one of ``PAGE_ACTIONS``. Keys are
written as ``aria-keyshortcuts`` writes them: ``KeyboardEvent.key`` names (``ArrowLeft``,
``Backspace``, ``?``), letters in upper case (the page takes either case), ``Space`` for
the space bar, and ``Control+`` in front of a key held with Ctrl (or Cmd). The order is
the help's and the docs' order.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass

# What the page does besides answering; label.js names the same four.
PAGE_ACTIONS: tuple[str, ...] = ("toggle", "replay", "undo", "help")
# The one modifier label.js reads ("Control+Z"; Cmd counts as Control, as on a Mac).
MODIFIERS: tuple[str, ...] = ("Control",)

# How a key is shown on a button, in the help and in the docs; other names as written.
SHOWN = {"ArrowLeft": "←", "ArrowRight": "→", "ArrowUp": "↑", "ArrowDown": "↓", "Control": "Ctrl"}
MARKER_BEGIN = "<!-- keys: generated from app/contract/keys.py by `preflab keys docs`; do not edit -->"
MARKER_END = "<!-- /keys -->"


@dataclass(frozen=True)
class Shortcut:
    action: str  # a label choice or one of PAGE_ACTIONS
    keys: tuple[str, ...]  # aria-keyshortcuts names; the first is the button's hint
    label: str  # the button's text (the play/pause button starts with it)
    help: str  # what the help dialog and the docs say the keys do

    @property
    def aria(self) -> str:
        """The button's ``aria-keyshortcuts``."""
        return " ".join(self.keys)

    @property
    def hint(self) -> str:
        """The key shown on the button: the first one."""
        return "+".join(shown(self.keys[0]))

    def key_list(self, wrap: Callable[[str], str]) -> str:
        """Every key, each part wrapped (``<kbd>``, backticks): "A", "A or B", "A, B or C"."""
        names = ["+".join(wrap(part) for part in shown(key)) for key in self.keys]
        return names[0] if len(names) == 1 else ", ".join(names[:-1]) + " or " + names[-1]


def shown(key: str) -> list[str]:
    """A key's parts as shown: ``Control+Z`` -> ``["Ctrl", "Z"]``."""
    parts = [key] if key == "+" else key.split("+")
    return [SHOWN.get(part, part) for part in parts]


KEY_MAP: tuple[Shortcut, ...] = (
    Shortcut("left", ("ArrowLeft",), "Left is better", "Left is better"),
    Shortcut("right", ("ArrowRight",), "Right is better", "Right is better"),
    Shortcut("equal", ("ArrowUp", "E"), "Equal", "Equal (both equally good or bad)"),
    Shortcut("cant_tell", ("ArrowDown", "C"), "Can't tell", "Can't tell"),
    Shortcut("skip", ("S",), "Skip", "Skip this pair"),
    Shortcut("toggle", ("Space",), "Pause", "Pause / play both clips"),
    Shortcut("replay", ("R",), "Replay", "Replay both clips from the start"),
    Shortcut(
        "undo",
        ("U", "Backspace", "Control+Z"),
        "Undo last answer",
        "Undo the last answer and show that pair again",
    ),
    Shortcut("help", ("?",), "Keys", "Show or hide this help"),
)


def by_action() -> dict[str, Shortcut]:
    return {s.action: s for s in KEY_MAP}


def choices() -> list[Shortcut]:
    """The answers (every entry that is not a page action), in map order."""
    return [s for s in KEY_MAP if s.action not in PAGE_ACTIONS]


def answer_row() -> list[Shortcut]:
    """The answer buttons as they stand on the page: Left at the left edge, Right at the
    right edge, the others between them in map order."""
    middle = [s for s in choices() if s.action not in ("left", "right")]
    return [by_action()["left"], *middle, by_action()["right"]]


def for_script() -> list[dict[str, object]]:
    """What ``static/label.js`` reads from ``data-keys``: per action its keys, hint and label."""
    return [{"action": s.action, "keys": list(s.keys), "hint": s.hint, "label": s.label} for s in KEY_MAP]


def docs_table() -> str:
    """The key table of ``docs/labelling.md``, between its markers."""
    lines = [MARKER_BEGIN, "", "| Key | Does |", "|---|---|"]
    for s in KEY_MAP:
        text = s.help.replace("|", "\\|")
        lines.append(f"| {s.key_list(lambda part: f'`{part}`')} | {text} |")
    return "\n".join([*lines, "", MARKER_END])


def with_docs_table(markdown: str) -> str:
    """``markdown`` with the text between the key markers replaced by ``docs_table()``."""
    pattern = re.compile(re.escape(MARKER_BEGIN) + r".*?" + re.escape(MARKER_END), re.DOTALL)
    if len(pattern.findall(markdown)) != 1:
        raise ValueError(f"expected one key table between {MARKER_BEGIN!r} and {MARKER_END!r}")
    return pattern.sub(lambda _: docs_table(), markdown)
