"""The labelling page's playback speed, in Debian's headless Chromium against a real
uvicorn and real clips: the keys and buttons of the key map change the rate of both clips
together, the clips stay in step at that rate, and the rate holds for the next pairs, for
an undone pair and across reloads."""

from __future__ import annotations

import pytest

from app.contract import keys

from .conftest import seed
from .test_labelling_page import wait_new_pair

pytestmark = pytest.mark.browser

SLOWER = keys.by_action()["slower"].keys[0]
FASTER = keys.by_action()["faster"].keys[0]

# Clip seconds per wall second of the left clip, and the largest gap between the two
# clips' times, over ``ms`` of one loop (samples near a loop's ends are left out).
MEASURE_JS = """(ms) => new Promise((resolve) => {
  const pair = document.querySelector('.pair:not([hidden])');
  const [left, right] = pair.querySelectorAll('video');
  const rates = [], gaps = [];
  let last = null;
  const t0 = performance.now();
  const tick = () => {
    const now = performance.now(), l = left.currentTime, r = right.currentTime;
    const inside = l > 0.1 && l < 1.35 && r > 0.1 && r < 1.35 && !left.seeking && !right.seeking;
    if (inside) {
      gaps.push(Math.abs(l - r));
      if (last && l > last.l && now - last.now > 100) { rates.push((l - last.l) / ((now - last.now) / 1000)); last = { l, now }; }
      else if (!last || l < last.l) last = { l, now };
    } else last = null;
    if (now - t0 < ms) requestAnimationFrame(tick);
    else resolve({ rates, maxGap: gaps.length ? Math.max(...gaps) : null, samples: gaps.length });
  };
  requestAnimationFrame(tick);
})"""


def rates_on_screen(page) -> tuple[float, float, str]:
    s = page.evaluate("() => window.preflabSnapshot()")
    return s["left"]["playbackRate"], s["right"]["playbackRate"], page.locator("#speed").inner_text()


def wait_rate(page, rate: float) -> None:
    page.wait_for_function(
        "(r) => { const s = window.preflabSnapshot(); return s && s.bothPlaying && "
        "s.left.playbackRate === r && s.right.playbackRate === r; }",
        arg=rate,
    )
    assert page.locator("#speed").inner_text() == keys.rate_text(rate)


def assert_plays_at(page, rate: float) -> None:
    """Both clips advance at ``rate`` × wall time (loosely: the machine is shared), in step."""
    m = page.evaluate(MEASURE_JS, 1500)
    assert m["samples"] > 10 and m["rates"], m
    median = sorted(m["rates"])[len(m["rates"]) // 2]
    assert 0.7 * rate < median < 1.3 * rate, (rate, m)
    assert m["maxGap"] < 0.1, m


def test_speed_keys_set_both_clips_and_the_rate_holds_for_next_pairs_undo_and_reloads(
    sqlite_live_server, clip_files, page, artifacts
):
    server = sqlite_live_server
    s = seed(server, clip_files, [(0, 1), (2, 3), (4, 5), (6, 7)], name="speed")
    page.goto(f"{server.url}/t/{s.token}")
    first = wait_new_pair(page)
    assert rates_on_screen(page) == (1.0, 1.0, "1×")
    assert page.locator("#speed").get_attribute("data-changed") is None

    page.keyboard.press(FASTER)
    wait_rate(page, 1.5)
    page.keyboard.press(FASTER)
    wait_rate(page, 2.0)
    assert page.locator("#btn-faster").is_disabled()
    page.keyboard.press(FASTER)  # already the fastest: stays
    page.wait_for_timeout(100)
    wait_rate(page, 2.0)
    assert page.locator("#speed").get_attribute("data-changed") == ""
    assert_plays_at(page, 2.0)
    page.screenshot(path=str(artifacts / "labelling-speed-2x.png"))

    # The next pair (loaded ahead before the change) plays at 2× too, and so does the
    # pair that undo brings back.
    page.keyboard.press("ArrowLeft")
    second = wait_new_pair(page, first["comparisonId"])
    wait_rate(page, 2.0)
    page.keyboard.press("u")
    back = wait_new_pair(page, second["comparisonId"])
    assert back["comparisonId"] == first["comparisonId"]
    wait_rate(page, 2.0)

    # A reload keeps it.
    page.reload()
    wait_new_pair(page)
    wait_rate(page, 2.0)

    # Down to the slowest with the key and the button, kept across a reload too.
    page.keyboard.press(SLOWER)
    wait_rate(page, 1.5)
    page.locator("#btn-slower").click()
    wait_rate(page, 1.0)
    assert page.locator("#speed").get_attribute("data-changed") is None
    page.keyboard.press(SLOWER)
    wait_rate(page, 0.5)
    assert page.locator("#btn-slower").is_disabled() and not page.locator("#btn-faster").is_disabled()
    assert_plays_at(page, 0.5)
    page.reload()
    wait_new_pair(page)
    wait_rate(page, 0.5)
    assert page.js_errors == []


@pytest.mark.parametrize("rate_steps", [(FASTER, FASTER), (SLOWER,)], ids=["2x", "0.5x"])
def test_the_clips_are_pulled_back_in_step_at_any_rate(sqlite_live_server, clip_files, page, rate_steps):
    """Knocked 0.25 s apart mid-loop, the right clip is brought back within 50 ms of the
    left one (the drift limit), and both keep the rate."""
    server = sqlite_live_server
    s = seed(server, clip_files, [(0, 1), (2, 3)], name="speed-sync")
    page.goto(f"{server.url}/t/{s.token}")
    wait_new_pair(page)
    for key in rate_steps:
        page.keyboard.press(key)
    rate = 2.0 if FASTER in rate_steps else 0.5
    wait_rate(page, rate)
    for _ in range(3):
        out = page.evaluate(
            """() => new Promise((resolve) => {
              const pair = document.querySelector('.pair:not([hidden])');
              const [left, right] = pair.querySelectorAll('video');
              const before = window.preflabSnapshot().driftCorrections;
              const wait = () => {
                if (!(left.currentTime > 0.1 && left.currentTime < 0.3)) return requestAnimationFrame(wait);
                right.currentTime = left.currentTime + 0.25;
                const t0 = performance.now();
                const gaps = [];
                const watch = () => {
                  const l = left.currentTime;
                  if (l >= 1.3 || left.ended || l < 0.1 || performance.now() - t0 > 1500) {
                    return resolve({ gaps, corrections: window.preflabSnapshot().driftCorrections - before,
                                     rates: [left.playbackRate, right.playbackRate] });
                  }
                  if (!right.seeking) gaps.push([Math.round(performance.now() - t0), l - right.currentTime]);
                  requestAnimationFrame(watch);
                };
                requestAnimationFrame(watch);
              };
              requestAnimationFrame(wait);
            })"""
        )
        assert out["corrections"] >= 1 and out["rates"] == [rate, rate], out
        # Once the correction has landed (at most a cooldown and a seek later), in step.
        late = [abs(gap) for t, gap in out["gaps"] if t > 250]
        assert late and max(late) <= 0.05, out
    assert page.js_errors == []
