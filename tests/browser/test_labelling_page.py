"""The labelling page in Debian's headless Chromium against a real uvicorn and real clips.

What a labeller would notice: two clips actually playing, keys that answer, undo that
brings the pair back, the next pair playing at once, answers that reach the database
exactly as shown (which clip was on which side), and clear messages for an empty queue,
a broken clip and a dropped connection. Screenshots land in test-artifacts/.
"""

from __future__ import annotations

import datetime as dt
import json
import shutil
import time

import httpx
import pytest

from app.db import Database
from app.models import Label
from app.settings import Settings

from .conftest import seed

pytestmark = pytest.mark.browser

LATENCY_BOUND_MS = 1500  # the target is 200 ms; this bound only catches a broken look-ahead

NEW_PAIR_JS = """(prev) => {
  const s = window.preflabSnapshot && window.preflabSnapshot();
  if (!s || s.comparisonId === prev || !s.bothPlaying) return null;
  const ok = (v) => v.readyState >= 3 && !v.paused && v.currentTime > 0;
  return ok(s.left) && ok(s.right) ? s : null;
}"""


PAGE_STATE_JS = """() => JSON.stringify({
  stats: window.preflabStats, pair: window.preflabSnapshot && window.preflabSnapshot(),
  stage: document.getElementById('stage-message').textContent,
  notice: document.getElementById('notice').textContent,
  saved: document.getElementById('save-state').textContent})"""


def wait_new_pair(page, previous: int | None = None, timeout: float = 15_000) -> dict:
    """The snapshot of the next pair on screen once both its clips are playing."""
    from playwright.sync_api import TimeoutError as PlaywrightTimeout

    try:
        handle = page.wait_for_function(NEW_PAIR_JS, arg=previous, timeout=timeout)
    except PlaywrightTimeout:
        raise AssertionError(f"no new pair playing (previous {previous}); page: {page.evaluate(PAGE_STATE_JS)}") from None
    return handle.json_value()


def assert_playing(page, snap: dict) -> None:
    """Both videos of the pair on screen advance: they are really playing, not just loaded."""
    visible = page.locator(".pair:not([hidden])")
    assert visible.count() == 1
    shown = [visible.locator(f".clip-{side} video").get_attribute("data-clip-id") for side in ("left", "right")]
    assert shown == [str(snap["left"]["clipId"]), str(snap["right"]["clipId"])]
    before = page.evaluate("() => window.preflabSnapshot()")
    page.wait_for_timeout(350)
    after = page.evaluate("() => window.preflabSnapshot()")
    for side in ("left", "right"):
        assert after[side]["readyState"] >= 3 and not after[side]["paused"], (side, after)
        # Advanced, or looped back to the start (clips are 1.5 s long).
        assert after[side]["currentTime"] != before[side]["currentTime"], (side, before, after)
    # The two clips run on one clock.
    assert abs(after["left"]["currentTime"] - after["right"]["currentTime"]) < 0.25, after


def labels_in_db(database_url: str, labeller_id: int) -> dict[int, Label]:
    db = Database(Settings(), url=database_url)
    try:
        with db.read_session() as s:
            rows = list(s.query(Label).filter(Label.labeller_id == labeller_id))
            s.expunge_all()
    finally:
        db.dispose()
    assert len({r.comparison_id for r in rows}) == len(rows)
    return {r.comparison_id: r for r in rows}


def wait_all_saved(page, timeout: float = 15_000) -> None:
    page.wait_for_function(
        "() => { const o = window.preflabStats.outbox; return o && o.pending === 0 && !o.sending; }", timeout=timeout
    )


def test_label_with_keyboard_undo_and_the_database_holds_what_was_shown(
    sqlite_live_server, clip_files, page, artifacts
):
    server = sqlite_live_server
    description = "Hop forward as fast as possible. <script>window.__xss = 1</script>"
    s = seed(server, clip_files, [(0, 1), (2, 3), (4, 5), (6, 7)], description=description)

    page.goto(f"{server.url}/t/{s.token}")
    page.wait_for_url(f"**/label/{s.experiment_id}")
    assert page.locator("#task-description").inner_text() == description  # shown as text, not run
    assert page.evaluate("() => window.__xss === undefined")

    first = wait_new_pair(page)
    assert_playing(page, first)
    page.wait_for_function("() => document.getElementById('queue-remaining').textContent === '4'")
    assert page.locator("#labelled-today").inner_text() == "0"
    page.screenshot(path=str(artifacts / "labelling-page.png"))
    page.set_viewport_size({"width": 640, "height": 900})
    page.wait_for_timeout(200)
    page.screenshot(path=str(artifacts / "labelling-page-narrow.png"), full_page=True)
    page.set_viewport_size({"width": 1280, "height": 800})

    # Space pauses both clips together and plays them again; R replays from the start.
    page.keyboard.press(" ")
    page.wait_for_function("() => { const s = window.preflabSnapshot(); return s.left.paused && s.right.paused; }")
    assert page.locator("#btn-toggle .btn-label").inner_text() == "Play"
    paused = page.evaluate("() => window.preflabSnapshot()")
    page.wait_for_timeout(300)
    assert page.evaluate("() => window.preflabSnapshot()")["left"]["currentTime"] == paused["left"]["currentTime"]
    page.keyboard.press(" ")
    page.wait_for_function("() => { const s = window.preflabSnapshot(); return !s.left.paused && !s.right.paused; }")
    page.wait_for_function("() => { const t = window.preflabSnapshot().left.currentTime; return t > 0.6 && t < 1.0; }")
    page.keyboard.press("r")
    page.wait_for_timeout(100)
    replayed = page.evaluate("() => window.preflabSnapshot()")  # without the replay: >= 0.7 s
    assert replayed["left"]["currentTime"] < 0.4 and replayed["right"]["currentTime"] < 0.4, replayed
    # ? shows the key map; Esc closes it.
    page.keyboard.press("?")
    assert page.locator("#help").is_visible() and "Undo the last answer" in page.locator("#help").inner_text()
    page.keyboard.press("Escape")
    page.wait_for_selector("#help", state="hidden")

    shown: dict[int, dict] = {}  # comparison id -> snapshot when answered
    page.keyboard.press("ArrowRight")
    second = wait_new_pair(page, first["comparisonId"])

    # Undo: the first pair comes back, same clips on the same sides, playing.
    page.keyboard.press("u")
    again = wait_new_pair(page, second["comparisonId"])
    assert again["comparisonId"] == first["comparisonId"]
    assert (again["left"]["clipId"], again["right"]["clipId"]) == (first["left"]["clipId"], first["right"]["clipId"])
    assert_playing(page, again)

    answers = [("ArrowLeft", "left"), ("ArrowDown", "cant_tell"), ("e", "equal"), ("ArrowRight", "right")]
    snap = again
    for key, choice in answers:
        page.wait_for_timeout(150)  # the labeller looks at the clips for a moment
        shown[snap["comparisonId"]] = {**snap, "choice": choice}
        page.keyboard.press(key)
        if len(shown) < len(answers):
            snap = wait_new_pair(page, snap["comparisonId"])
            if len(shown) == 1:
                # The pair that was on screen when undo was pressed is next again.
                assert snap["comparisonId"] == second["comparisonId"]

    page.wait_for_selector("#stage-message:has-text('No pairs waiting')")
    wait_all_saved(page)
    page.wait_for_function("() => document.getElementById('save-state').dataset.state === 'saved'")
    page.wait_for_function("() => document.getElementById('labelled-today').textContent === '4'")
    assert page.locator("#queue-remaining").inner_text() == "0"
    page.screenshot(path=str(artifacts / "labelling-page-done.png"))

    labels = labels_in_db(server.database_url, s.labeller_id)
    assert set(labels) == set(s.comparison_ids) == set(shown)
    for comparison_id, seen in shown.items():
        label = labels[comparison_id]
        assert label.choice == seen["choice"]
        assert (label.left_clip_id, label.right_clip_id) == (seen["left"]["clipId"], seen["right"]["clipId"])
        expected_chosen = {"left": seen["left"]["clipId"], "right": seen["right"]["clipId"]}.get(seen["choice"])
        assert label.chosen_clip_id == expected_chosen
        assert label.response_ms is not None and 100 <= label.response_ms < 60_000
    # The undone "right" never survived: the first pair holds only the later "left".
    assert labels[first["comparisonId"]].choice == "left"

    stats = page.evaluate("() => window.preflabStats")
    assert page.js_errors == []
    switch_ms = stats["switchMs"]
    assert len(switch_ms) == 4, stats  # every answer but the last had a next pair waiting
    assert max(switch_ms) < LATENCY_BOUND_MS, switch_ms
    (artifacts / "latency.json").write_text(
        json.dumps({"switchMs": switch_ms, "firstFrameMs": stats["firstFrameMs"], "undoMs": stats["undoMs"],
                    "initialMs": stats["initialMs"], "driftCorrections": stats["driftCorrections"]}, indent=2)
    )
    print(f"\nanswer -> next pair playing (ms): {switch_ms}; first frames: {stats['firstFrameMs']}; "
          f"undo: {stats['undoMs']}; first pair after page start: {stats['initialMs']} ms")
    # A reload says the answers are saved, not "No answers yet".
    page.reload()
    page.wait_for_function("() => document.getElementById('labelled-today').textContent === '4'")
    assert page.locator("#save-state").inner_text() == "All answers saved"


def test_empty_queue_says_so_then_picks_up_new_pairs(sqlite_live_server, clip_files, page, artifacts):
    server = sqlite_live_server
    s = seed(server, clip_files, [], name="empty-test")
    page.goto(f"{server.url}/t/{s.token}")
    message = page.locator("#stage-message")
    message.wait_for()
    assert "No pairs waiting" in message.inner_text() and "checking again" in message.inner_text()
    assert page.locator("button[data-choice='left']").is_disabled()
    page.screenshot(path=str(artifacts / "labelling-empty-queue.png"))

    # The trainer adds a pair; the open page finds it on its next poll, no reload.
    with httpx.Client(base_url=server.url + "/api/v1", headers=s.admin, timeout=10) as api:
        for i in (0, 1):
            shutil.copy(clip_files[i], server.data_dir / f"clips/empty-test-{i}.mp4")
        clips = [{"key": f"late-{i}", "video_path": f"clips/empty-test-{i}.mp4", "n_steps": 188, "fps": 30.0} for i in (0, 1)]
        ids = [c["id"] for c in api.post(f"/experiments/{s.experiment_id}/clips", json={"clips": clips}).json()["data"]]
        body = {"comparisons": [{"clip_a_id": ids[0], "clip_b_id": ids[1]}]}
        assert api.post(f"/experiments/{s.experiment_id}/comparisons", json=body).status_code == 201
    snap = wait_new_pair(page, timeout=15_000)
    assert {snap["left"]["clipId"], snap["right"]["clipId"]} == set(ids)
    assert page.locator("#stage-message").is_hidden()
    assert page.js_errors == []


def test_a_clip_that_fails_to_load_is_reported_and_can_be_skipped(sqlite_live_server, clip_files, page, artifacts):
    server = sqlite_live_server
    s = seed(server, clip_files, [(0, 1), (2, 3)], missing=(1,), name="broken-test")
    page.goto(f"{server.url}/t/{s.token}")
    page.wait_for_selector("#stage-message:has-text('Could not load')")
    # First the browser's own error, then (after a HEAD request) why: the file is missing.
    page.wait_for_selector(".pair:not([hidden]) .clip-error:has-text('missing on the server (HTTP 404)')")
    assert page.locator(".pair:not([hidden]) .clip-error:visible").count() == 1  # only the broken side
    broken = page.evaluate("() => window.preflabSnapshot()")
    assert broken["comparisonId"] == s.comparison_ids[0]
    page.screenshot(path=str(artifacts / "labelling-broken-clip.png"))

    page.keyboard.press("s")
    nxt = wait_new_pair(page, broken["comparisonId"])
    assert nxt["comparisonId"] == s.comparison_ids[1]
    assert page.locator("#stage-message").is_hidden()
    wait_all_saved(page)
    labels = labels_in_db(server.database_url, s.labeller_id)
    assert labels[broken["comparisonId"]].choice == "skip"
    assert labels[broken["comparisonId"]].chosen_clip_id is None


def test_answers_made_offline_are_kept_and_sent_when_back(sqlite_live_server, clip_files, browser, artifacts):
    server = sqlite_live_server
    s = seed(server, clip_files, [(0, 1), (2, 3), (4, 5)], name="offline-test")
    context = browser.new_context(viewport={"width": 1280, "height": 800})
    try:
        page = context.new_page()
        page.goto(f"{server.url}/t/{s.token}")
        first = wait_new_pair(page)
        # Let the look-ahead pairs finish loading while the network is still there.
        page.wait_for_function("() => [...document.querySelectorAll('video')].every(v => v.readyState >= 4)")

        context.set_offline(True)
        page.keyboard.press("ArrowLeft")
        second = wait_new_pair(page, first["comparisonId"])  # the next pair was already loaded
        page.wait_for_function("() => document.getElementById('save-state').dataset.state === 'failed'")
        assert "Not sent yet" in page.locator("#save-state").inner_text()
        page.screenshot(path=str(artifacts / "labelling-offline.png"))
        assert labels_in_db(server.database_url, s.labeller_id) == {}
        page.wait_for_timeout(2000)  # the answer waits in the browser

        context.set_offline(False)
        wait_all_saved(page, timeout=20_000)
        labels = labels_in_db(server.database_url, s.labeller_id)
        assert [(c, l.choice, l.left_clip_id) for c, l in labels.items()] == [
            (first["comparisonId"], "left", first["left"]["clipId"])
        ]
        # Stamped with when it was given, beside when the server got it (same machine's clock).
        label = labels[first["comparisonId"]]
        assert label.created_at - label.answered_at >= dt.timedelta(seconds=2)

        # Offline again, answer, and close the tab: the answer waits in localStorage...
        context.set_offline(True)
        page.keyboard.press("ArrowRight")
        page.wait_for_function("() => window.preflabStats.outbox.pending === 1")
        page.close()
        context.set_offline(False)
        # ...and the next visit sends it before anything else.
        page = context.new_page()
        page.goto(f"{server.url}/label/{s.experiment_id}")
        wait_new_pair(page, second["comparisonId"])
        wait_all_saved(page)
        deadline = time.monotonic() + 10
        while len(labels := labels_in_db(server.database_url, s.labeller_id)) < 2 and time.monotonic() < deadline:
            time.sleep(0.2)
        assert labels[second["comparisonId"]].choice == "right"
        assert labels[second["comparisonId"]].right_clip_id == second["right"]["clipId"]
    finally:
        context.close()


def test_answers_given_while_the_experiment_is_paused_wait_in_the_browser_and_land_when_it_resumes(
    sqlite_live_server, clip_files, page, artifacts
):
    server = sqlite_live_server
    s = seed(server, clip_files, [(0, 1), (2, 3), (4, 5)], name="pause-test")
    page.goto(f"{server.url}/t/{s.token}")
    first = wait_new_pair(page)
    page.wait_for_function("() => [...document.querySelectorAll('video')].every(v => v.readyState >= 4)")
    with httpx.Client(base_url=server.url + "/api/v1", headers=s.admin, timeout=10) as api:
        assert api.patch(f"/experiments/{s.experiment_id}", json={"status": "paused"}).status_code == 200

        # The pairs already loaded can still be answered; the server refuses to store them...
        page.keyboard.press("ArrowLeft")
        second = wait_new_pair(page, first["comparisonId"])
        page.wait_for_function("() => document.getElementById('save-state').textContent.includes('paused')")
        page.keyboard.press("ArrowRight")
        third = wait_new_pair(page, second["comparisonId"])
        page.keyboard.press("ArrowUp")
        # ...and with nothing left to show, the page says why instead of "no pairs waiting".
        page.wait_for_selector("#stage-message:has-text('not taking labels now')")
        page.screenshot(path=str(artifacts / "labelling-paused.png"))
        assert page.evaluate("() => window.preflabStats.outbox.pending") == 3
        assert labels_in_db(server.database_url, s.labeller_id) == {}

        assert api.patch(f"/experiments/{s.experiment_id}", json={"status": "active"}).status_code == 200
    wait_all_saved(page, timeout=40_000)
    labels = labels_in_db(server.database_url, s.labeller_id)
    assert {c: (l.choice, l.left_clip_id) for c, l in labels.items()} == {
        first["comparisonId"]: ("left", first["left"]["clipId"]),
        second["comparisonId"]: ("right", second["left"]["clipId"]),
        third["comparisonId"]: ("equal", third["left"]["clipId"]),
    }
    assert "All answers saved" in page.locator("#save-state").inner_text()
    page.wait_for_selector("#stage-message:has-text('No pairs waiting')", timeout=20_000)
    assert page.js_errors == []
