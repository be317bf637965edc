"""Answering how much better on the labelling page, in Debian's headless Chromium against a
real uvicorn and real clips: where the experiment asks (``preference_strength``) the
arrows say "much", Shift with an arrow or the buttons say "slightly", and the database
holds each answer's strength against the clips shown; where it does not ask, Shift
changes nothing and no label has a strength."""

from __future__ import annotations

import pytest

from .conftest import seed
from .test_labelling_page import labels_in_db, wait_all_saved, wait_new_pair

pytestmark = pytest.mark.browser


def _press(page, key: str, previous: int) -> dict:
    page.keyboard.press(key)
    return wait_new_pair(page, previous)


def test_much_and_slightly_by_key_and_button_reach_the_database(sqlite_live_server, clip_files, page, artifacts):
    server = sqlite_live_server
    pairs = [(0, 1), (2, 3), (4, 5), (6, 7), (0, 2), (1, 3), (4, 6)]
    s = seed(server, clip_files, pairs, name="strength", config={"preference_strength": True})
    page.goto(f"{server.url}/t/{s.token}")
    snap = wait_new_pair(page)
    assert page.locator("button[data-strength='slightly']").count() == 2
    page.screenshot(path=str(artifacts / "labelling-strength.png"))

    expected: dict[int, tuple[str, str | None, int | None]] = {}  # comparison -> (choice, strength, chosen clip)

    def answered(choice: str, strength: str | None) -> None:
        chosen = {"left": snap["left"]["clipId"], "right": snap["right"]["clipId"]}.get(choice)
        expected[snap["comparisonId"]] = (choice, strength, chosen)

    for key, choice, strength in [
        ("ArrowLeft", "left", "much"),
        ("Shift+ArrowRight", "right", "slightly"),
        ("Shift+ArrowLeft", "left", "slightly"),
        ("ArrowUp", "equal", None),
    ]:
        answered(choice, strength)
        snap = _press(page, key, snap["comparisonId"])
        if key == "Shift+ArrowLeft":
            assert "Left is slightly better" in page.locator("#notice").inner_text()

    # The buttons say the same; the notice says which.
    answered("right", "slightly")
    page.locator("button[data-choice='right'][data-strength='slightly']").click()
    snap = wait_new_pair(page, snap["comparisonId"])

    # Undo a "slightly" and answer the pair again with "much": the database holds the second.
    answered("left", "slightly")
    again = snap
    snap = _press(page, "Shift+ArrowLeft", snap["comparisonId"])
    wait_all_saved(page)
    back = _press(page, "u", snap["comparisonId"])
    assert back["comparisonId"] == again["comparisonId"]
    assert "Undone: Left is slightly better" in page.locator("#notice").inner_text()
    snap = back
    answered("left", "much")
    snap = _press(page, "ArrowLeft", snap["comparisonId"])

    wait_all_saved(page)
    labels = labels_in_db(server.database_url, s.labeller_id)
    got = {c: (label.choice, label.strength, label.chosen_clip_id) for c, label in labels.items()}
    assert got == expected
    assert page.js_errors == []


def test_an_experiment_that_does_not_ask_is_unchanged(sqlite_live_server, clip_files, page):
    server = sqlite_live_server
    s = seed(server, clip_files, [(0, 1), (2, 3), (4, 5)], name="no-strength")
    page.goto(f"{server.url}/t/{s.token}")
    snap = wait_new_pair(page)
    assert page.locator("button[data-strength]").count() == 0
    assert page.locator("button[data-choice]").count() == 5
    first = snap["comparisonId"]
    snap = _press(page, "Shift+ArrowLeft", first)  # Shift changes nothing: a plain "left"
    second = snap["comparisonId"]
    _press(page, "ArrowRight", second)
    wait_all_saved(page)
    labels = labels_in_db(server.database_url, s.labeller_id)
    assert {c: (label.choice, label.strength) for c, label in labels.items()} == {
        first: ("left", None),
        second: ("right", None),
    }
    assert page.js_errors == []
