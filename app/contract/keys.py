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
the space bar, ``Control+`` in front of a key held with Ctrl (or Cmd) and ``Shift+`` in
front of a named key held with Shift (a character such as ``?`` already says whether
Shift was held). The order is the help's and the docs' order.

An experiment that asks how much better (its ``preference_strength`` setting) gets
``key_map(strength=True)``: the arrows answer "much better", as they answer "better"
everywhere else (the hard target), and Shift with an arrow answers "slightly better"
(the soft target); every other key is the same. Without it the page is ``KEY_MAP``.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass, replace

from app.contract.choices import MUCH, SLIGHTLY

# What the page does besides answering; label.js names the same ones.
PAGE_ACTIONS: tuple[str, ...] = ("toggle", "replay", "slower", "faster", "undo", "help")
# The modifiers label.js reads: "Control+Z" (Cmd counts as Control, as on a Mac), and
# "Shift+ArrowLeft" (Shift with a named key only).
MODIFIERS: tuple[str, ...] = ("Control", "Shift")
# The playback speeds "slower" and "faster" step through (both clips always at one).
PLAYBACK_RATES: tuple[float, ...] = (0.5, 1.0, 1.5, 2.0)
NORMAL_RATE = 1.0


def rate_text(rate: float) -> str:
    """A speed as the page shows it: ``0.5×``, ``1×``."""
    return f"{rate:g}×"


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
    strength: str | None = None  # an answer's strength, where the experiment asks (choices.STRENGTHS)

    @property
    def answer(self) -> str:
        """What the entry answers, as the page names it: ``left``, ``left:slightly``; for a
        page action, its name."""
        return self.action if self.strength is None else f"{self.action}:{self.strength}"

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
        "slower",
        ("[", "-"),
        "Slower",
        f"Play both clips slower ({', '.join(map(rate_text, PLAYBACK_RATES))}; kept for the next pairs)",
    ),
    Shortcut("faster", ("]", "+", "="), "Faster", "Play both clips faster"),
    Shortcut(
        "undo",
        ("U", "Backspace", "Control+Z"),
        "Undo last answer",
        "Undo the last answer and show that pair again",
    ),
    Shortcut("help", ("?",), "Keys", "Show or hide this help"),
)


# What changes where the experiment asks how much better: the arrows say "much", and
# Shift with an arrow says "slightly" (one keypress either way; the plain arrow keeps the
# hard target it has on every experiment).
_MUCH = {
    "left": ("Left is much better", "Left is much better"),
    "right": ("Right is much better", "Right is much better"),
}
_SLIGHTLY = {
    "left": Shortcut("left", ("Shift+ArrowLeft",), "Left is slightly better", "Left is slightly better", SLIGHTLY),
    "right": Shortcut("right", ("Shift+ArrowRight",), "Right is slightly better", "Right is slightly better", SLIGHTLY),
}


def key_map(strength: bool = False) -> tuple[Shortcut, ...]:
    """The page's map: ``KEY_MAP``, or where the experiment asks how much better, with
    much/slightly for left and right (each "slightly" entry after its "much" one)."""
    if not strength:
        return KEY_MAP
    out: list[Shortcut] = []
    for s in KEY_MAP:
        if s.action in _MUCH:
            label, help_text = _MUCH[s.action]
            out += [replace(s, label=label, help=help_text, strength=MUCH), _SLIGHTLY[s.action]]
        else:
            out.append(s)
    return tuple(out)


def by_action(strength: bool = False) -> dict[str, Shortcut]:
    """Entries by ``answer``: ``left`` (or, with strength, ``left:much``), ``left:slightly``, ``undo``…"""
    return {s.answer: s for s in key_map(strength)}


def choices(strength: bool = False) -> list[Shortcut]:
    """The answers (every entry that is not a page action), in map order."""
    return [s for s in key_map(strength) if s.action not in PAGE_ACTIONS]


def answer_row(strength: bool = False) -> list[Shortcut]:
    """The answer buttons as they stand on the page: Left at the left edge, Right at the
    right edge, the others between them in map order; where strength is asked, "much"
    outermost and "slightly" next to it."""
    answers = choices(strength)
    left = [s for s in answers if s.action == "left"]
    right = [s for s in answers if s.action == "right"]
    middle = [s for s in answers if s.action not in ("left", "right")]
    return [*left, *middle, *reversed(right)]


def for_script(strength: bool = False) -> list[dict[str, object]]:
    """What ``static/label.js`` reads from ``data-keys``: per entry its action, strength
    (answers, where asked), keys, hint and label."""
    return [
        {"action": s.action, "strength": s.strength, "keys": list(s.keys), "hint": s.hint, "label": s.label}
        for s in key_map(strength)
    ]


def _table(entries: tuple[Shortcut, ...] | list[Shortcut]) -> list[str]:
    lines = ["| Key | Does |", "|---|---|"]
    for s in entries:
        text = s.help.replace("|", "\\|")
        lines.append(f"| {s.key_list(lambda part: f'`{part}`')} | {text} |")
    return lines


def docs_table() -> str:
    """The key tables of ``docs/labelling.md``, between its markers: every experiment's,
    then what differs where the experiment asks how much better."""
    changed = [s for s in key_map(strength=True) if s.strength is not None]
    lines = [MARKER_BEGIN, "", *_table(KEY_MAP), ""]
    lines += ["Where the experiment asks how much better (`preference_strength`), these instead:", ""]
    lines += [*_table(changed), "", MARKER_END]
    return "\n".join(lines)


def with_docs_table(markdown: str) -> str:
    """``markdown`` with the text between the key markers replaced by ``docs_table()``."""
    pattern = re.compile(re.escape(MARKER_BEGIN) + r".*?" + re.escape(MARKER_END), re.DOTALL)
    if len(pattern.findall(markdown)) != 1:
        raise ValueError(f"expected one key table between {MARKER_BEGIN!r} and {MARKER_END!r}")
    return pattern.sub(lambda _: docs_table(), markdown)
