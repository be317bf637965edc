"""The labelling page's keys, checked entry by entry against the one key map
(``app/contract/keys.py``) in Debian's headless Chromium: what the buttons and the help
show, and that every key in the map does what the map says (answers reach the
database with the map's choice)."""

from __future__ import annotations

import json

import pytest

from app.contract import keys

from .conftest import seed
from .test_labelling_page import labels_in_db, wait_all_saved, wait_new_pair

pytestmark = pytest.mark.browser

PLAYBACK_IDS = {"toggle": "btn-toggle", "replay": "btn-replay", "slower": "btn-slower", "faster": "btn-faster",
                "undo": "btn-undo", "help": "btn-help"}
# Every answer key in the map, in map order: (key, choice).
ANSWER_KEYS = [(key, s.action) for s in keys.choices() for key in s.keys]


@pytest.mark.parametrize("strength", [False, True], ids=["plain", "strength"])
def test_the_buttons_and_the_help_show_the_key_map(sqlite_live_server, clip_files, page, strength):
    """On an experiment that asks how much better (preference_strength) too: its map."""
    server = sqlite_live_server
    s = seed(server, clip_files, [], name="keymap-show", config={"preference_strength": strength})
    page.goto(f"{server.url}/t/{s.token}")
    page.locator("#stage-message").wait_for()
    key_map = keys.key_map(strength)

    buttons = page.locator("button[data-choice]")
    assert buttons.count() == len(keys.answer_row(strength))
    for i, entry in enumerate(keys.answer_row(strength)):
        b = buttons.nth(i)
        assert b.get_attribute("data-choice") == entry.action
        assert b.get_attribute("data-strength") == entry.strength
        assert b.get_attribute("aria-keyshortcuts") == entry.aria
        assert b.locator("kbd").inner_text() == entry.hint
        assert " ".join(b.inner_text().split()) in (f"{entry.hint} {entry.label}", f"{entry.label} {entry.hint}")
    for action, button_id in PLAYBACK_IDS.items():
        entry = keys.by_action()[action]
        b = page.locator(f"#{button_id}")
        assert b.get_attribute("aria-keyshortcuts") == entry.aria
        assert b.locator("kbd").inner_text() == entry.hint
        assert b.inner_text().startswith(entry.label)

    page.keyboard.press(keys.by_action()["help"].keys[0])
    rows = page.locator("#help table.keys tr")
    assert rows.count() == len(key_map)
    for i, entry in enumerate(key_map):
        shown, does = rows.nth(i).locator("td").all_inner_texts()
        assert shown == entry.key_list(lambda part: part), (i, shown)
        assert does == entry.help
    page.keyboard.press("Escape")
    page.wait_for_selector("#help", state="hidden")
    # label.js is handed the same map, and nothing else decides its keys.
    assert json.loads(page.locator("#label-app").get_attribute("data-keys")) == keys.for_script(strength)
    assert page.js_errors == []


def _check_playback(page, action: str, key: str) -> None:
    """One page-action key does what its button does."""
    snap = "window.preflabSnapshot()"
    if action == "toggle":
        page.keyboard.press(key)
        page.wait_for_function(f"() => {{ const s = {snap}; return s.left.paused && s.right.paused; }}")
        page.keyboard.press(key)
        page.wait_for_function(f"() => {{ const s = {snap}; return !s.left.paused && !s.right.paused; }}")
    elif action == "replay":
        page.wait_for_function(f"() => {{ const t = {snap}.left.currentTime; return t > 0.6 && t < 1.0; }}")
        page.keyboard.press(key)
        page.wait_for_timeout(100)
        replayed = page.evaluate(f"() => {snap}")  # without the replay: >= 0.7 s
        assert replayed["left"]["currentTime"] < 0.4 and replayed["right"]["currentTime"] < 0.4, (key, replayed)
    elif action in ("slower", "faster"):
        # One step from 1× and back with the other action's first key; both clips follow.
        rates = list(keys.PLAYBACK_RATES)
        step, back = (-1, "faster") if action == "slower" else (+1, "slower")
        expected = rates[rates.index(keys.NORMAL_RATE) + step]
        page.keyboard.press(key)
        page.wait_for_function(
            f"(r) => {{ const s = {snap}; return s.left.playbackRate === r && s.right.playbackRate === r; }}", arg=expected
        )
        assert page.locator("#speed").inner_text() == keys.rate_text(expected), key
        page.keyboard.press(keys.by_action()[back].keys[0])
        page.wait_for_function(f"() => {snap}.left.playbackRate === 1 && {snap}.right.playbackRate === 1")
    elif action == "help":
        page.keyboard.press(key)
        page.wait_for_selector("#help", state="visible")
        page.keyboard.press(key)  # the same key closes it
        page.wait_for_selector("#help", state="hidden")
    else:
        raise AssertionError(f"no check for the page action {action!r}: add one")


def _press(page, key: str, previous: int, what: str) -> dict:
    """Press ``key`` and return the next pair on screen, saying which key failed if none comes."""
    page.keyboard.press(key)
    try:
        return wait_new_pair(page, previous)
    except AssertionError as exc:
        raise AssertionError(f"{key!r} ({what}) showed no other pair: {exc}") from None


def test_every_key_in_the_map_does_what_the_map_says(sqlite_live_server, clip_files, page):
    server = sqlite_live_server
    pairs = [(0, 1), (2, 3), (4, 5), (6, 7), (0, 2), (1, 3), (4, 6), (5, 7)]
    assert len(pairs) > len(ANSWER_KEYS)  # one pair left over: the last answer has a next pair
    s = seed(server, clip_files, pairs, name="keymap-keys")
    page.goto(f"{server.url}/t/{s.token}")
    snap = wait_new_pair(page)

    for entry in keys.KEY_MAP:
        if entry.action in keys.PAGE_ACTIONS and entry.action != "undo":  # undo: below, with answers
            for key in entry.keys:
                _check_playback(page, entry.action, key)

    undo_keys = list(keys.by_action()["undo"].keys)
    answered: dict[int, str] = {}
    for key, choice in ANSWER_KEYS:
        nxt = _press(page, key, snap["comparisonId"], choice)
        if undo_keys:
            # Each undo key brings the pair just answered back; then it is answered again.
            undo_key = undo_keys.pop(0)
            back = _press(page, undo_key, nxt["comparisonId"], "undo")
            assert back["comparisonId"] == snap["comparisonId"], undo_key
            nxt = _press(page, key, snap["comparisonId"], choice)
        answered[snap["comparisonId"]] = choice
        snap = nxt
    assert undo_keys == []  # every undo key was pressed

    wait_all_saved(page)
    labels = labels_in_db(server.database_url, s.labeller_id)
    assert {c: label.choice for c, label in labels.items()} == answered
    assert len(answered) == len(ANSWER_KEYS)
    assert page.js_errors == []
