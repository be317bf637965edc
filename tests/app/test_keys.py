"""The labelling page's one key map (``app/contract/keys.py``): it names exactly the
choices the server stores, no key does two things, and docs/labelling.md shows it.
The browser side (buttons, help and handler made from it) is tests/browser/test_key_map.py."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from app.contract import keys
from app.contract.choices import CHOICES, STRENGTH_CHOICES, STRENGTHS
from preflab.cli import app

ROOT = Path(__file__).resolve().parents[2]


def test_the_map_answers_with_exactly_the_choices_the_server_stores():
    answers = [s.action for s in keys.choices()]
    assert sorted(answers) == sorted(CHOICES)
    actions = [s.action for s in keys.KEY_MAP]
    assert len(actions) == len(set(actions))
    assert set(actions) - set(CHOICES) == set(keys.PAGE_ACTIONS)
    # The row of buttons: Left at the left edge, Right at the right, every choice once.
    row = [s.action for s in keys.answer_row()]
    assert row[0] == "left" and row[-1] == "right" and sorted(row) == sorted(CHOICES)


def test_where_strength_is_asked_left_and_right_say_much_or_slightly_and_nothing_else_changes():
    plain, strong = keys.KEY_MAP, keys.key_map(strength=True)
    answers = [(s.action, s.strength) for s in keys.choices(strength=True)]
    assert sorted(answers, key=str) == sorted(
        [(c, None) for c in CHOICES if c not in STRENGTH_CHOICES] + [(c, st) for c in STRENGTH_CHOICES for st in STRENGTHS],
        key=str,
    )
    # The arrows keep their keys (now "much": the same hard target); Shift with them says "slightly".
    by = keys.by_action(strength=True)
    assert by["left:much"].keys == keys.by_action()["left"].keys == ("ArrowLeft",)
    assert by["left:slightly"].keys == ("Shift+ArrowLeft",) and by["right:slightly"].keys == ("Shift+ArrowRight",)
    assert by["left:slightly"].hint == "Shift+←" and by["left:slightly"].aria == "Shift+ArrowLeft"
    assert [s for s in strong if s.action not in STRENGTH_CHOICES] == [s for s in plain if s.action not in STRENGTH_CHOICES]
    row = [s.answer for s in keys.answer_row(strength=True)]
    assert row[:2] == ["left:much", "left:slightly"] and row[-2:] == ["right:slightly", "right:much"]
    assert all(e["strength"] is None for e in keys.for_script())
    assert {e["strength"] for e in keys.for_script(strength=True) if e["action"] in STRENGTH_CHOICES} == set(STRENGTHS)


def test_speeds_step_from_normal_and_read_as_the_page_shows_them():
    assert keys.NORMAL_RATE in keys.PLAYBACK_RATES and list(keys.PLAYBACK_RATES) == sorted(keys.PLAYBACK_RATES)
    assert [keys.rate_text(r) for r in keys.PLAYBACK_RATES] == ["0.5×", "1×", "1.5×", "2×"]
    assert "0.5×, 1×, 1.5×, 2×" in keys.by_action()["slower"].help


@pytest.mark.parametrize("strength", [False, True])
def test_no_key_does_two_things_and_each_is_one_the_page_can_read(strength):
    seen: dict[str, str] = {}
    for s in keys.key_map(strength):
        assert s.keys and s.label and s.help, s
        for key in s.keys:
            *mods, name = key.split("+") if key != "+" else ["+"]
            assert set(mods) <= set(keys.MODIFIERS) and name, key
            assert len(name) > 1 or name == name.upper(), f"{key}: letters are written in upper case"
            # Shift only with a named key: a character such as "?" already says whether Shift was held.
            assert "Shift" not in mods or len(name) > 1, key
            folded = key.lower()  # the page reads E and e alike
            assert folded not in seen, f"{key} is both {seen[folded]} and {s.answer}"
            seen[folded] = s.answer


def test_the_shown_keys_are_the_ones_a_labeller_presses():
    by = keys.by_action()
    assert by["left"].hint == "←" and by["undo"].hint == "U"
    assert by["equal"].key_list(lambda p: f"[{p}]") == "[↑] or [E]"
    assert by["undo"].key_list(lambda p: f"[{p}]") == "[U], [Backspace] or [Ctrl]+[Z]"
    assert by["undo"].aria == "U Backspace Control+Z"


def test_the_key_table_in_the_docs_is_generated_from_the_map(tmp_path):
    runner = CliRunner()
    result = runner.invoke(app, ["keys", "docs", "--check"])
    assert result.exit_code == 0, f"run `preflab keys docs`: {result.output}"
    text = (ROOT / "docs" / "labelling.md").read_text()
    table = text[text.index(keys.MARKER_BEGIN) : text.index(keys.MARKER_END)]
    for s in (*keys.KEY_MAP, *keys.key_map(strength=True)):
        assert f"| {s.key_list(lambda p: f'`{p}`')} | {s.help} |" in table, s

    # A key changed in the map but not in the docs: --check fails, a write fixes only the table.
    stale = tmp_path / "labelling.md"
    stale.write_text(text.replace("| `S` | Skip this pair |", "| `K` | Skip this pair |"))
    assert runner.invoke(app, ["keys", "docs", "--check", "--out", str(stale)]).exit_code == 1
    assert runner.invoke(app, ["keys", "docs", "--out", str(stale)]).exit_code == 0
    assert stale.read_text() == text
    # A page without the markers is an error, not a silently untouched file.
    unmarked = tmp_path / "unmarked.md"
    unmarked.write_text("# no table here\n")
    result = runner.invoke(app, ["keys", "docs", "--out", str(unmarked)])
    assert result.exit_code == 1 and unmarked.read_text() == "# no table here\n"


def test_the_map_imports_without_the_server_or_the_trainer():
    code = "import sys, app.contract.keys; print(sorted(m for m in sys.modules if m.split('.')[0] in ('fastapi', 'sqlalchemy', 'torch', 'trainer', 'jinja2')))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    assert out.stdout.strip() == "[]"
