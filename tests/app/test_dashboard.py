"""The operator's dashboard and the status/metrics API, against a real uvicorn.

The database is seeded directly (as the trainer worker writes it): three rounds of clips
and pairs, metrics per round (one written twice, as a resumed worker does), the worker's
heartbeat, and labels by two labellers built so that labeller agreement has one right
answer that a careless count would miss: two pairs where the labellers pressed
*different* keys for the *same* clip (sides were swapped), one pair where they pressed the
same key for different clips, one equal/equal, and pairs with skip / can't tell that must
not count.
"""

from __future__ import annotations

import datetime as dt
import re
import xml.etree.ElementTree as ET
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import pytest

from app.auth import create_labeller
from app.db import Database
from app.models import Clip, Comparison, Experiment, Label, Metric, Round, WorkerState, utcnow
from app.contract.charts import RefLine, Series, bar_chart, line_chart, nice_ticks
from app.settings import Settings
from tests.conftest import LiveServer

SVG_NS = "{http://www.w3.org/2000/svg}"
DESCRIPTION = "Hop forward. <script>window.__pwned = 1</script> & don't fall"
BOB = "bob <svg onload=alert(1)>"

# Metrics as the worker records them: (name, round_index, value); None = experiment level.
METRICS = [
    ("bc_return", None, 815.3),
    ("expert_return", None, 3210.0),
    ("true_return_mean", 0, 815.3),
    ("true_return_std", 0, 120.0),
    ("true_return_mean", 1, 1410.0),
    ("true_return_std", 1, 200.0),
    ("true_return_mean", 2, 2225.0),
    ("true_return_std", 2, 150.0),
    ("reward_val_acc", 1, 0.55),
    ("reward_val_acc", 1, 0.62),  # the round was resumed and re-fitted: this value wins
    ("reward_val_acc", 2, 0.71),
    ("reward_val_loss", 1, 0.66),
    ("reward_val_loss", 2, 0.58),
    ("reward_train_loss", 1, 0.61),
    ("reward_train_loss", 2, 0.49),
    ("return_corr", 1, 0.35),
    ("return_corr", 2, 0.64),
    ("labels_total", 1, 6.0),
    ("labels_total", 2, 10.0),
    ("env_steps", 1, 20000.0),
    ("env_steps", 2, 40000.0),
]


@dataclass
class Seeded:
    experiment_id: int
    admin_token: str
    alice_token: str
    bob_token: str
    newest_video: str
    clip_ids: dict[str, int] = field(default_factory=dict)


def _db(url: str) -> Database:
    return Database(Settings(), url=url)


def seed(url: str, *, heartbeat_age_s: float = 5.0) -> Seeded:
    """Rounds 0-2 (6 clips and 3 pairs each, 2 labels wanted), one pair with no round, labels, metrics."""
    db = _db(url)
    now = utcnow()
    try:
        with db.session() as s:
            exp = Experiment(name="hopper-dash", env_id="Hopper-v5", description=DESCRIPTION)
            s.add(exp)
            s.flush()
            _, admin_token = create_labeller(s, "operator", role="admin")
            alice, alice_token = create_labeller(s, "alice")
            bob, bob_token = create_labeller(s, BOB)
            rounds = [Round(experiment_id=exp.id, index=i, status="done" if i < 2 else "running") for i in range(3)]
            s.add_all(rounds)
            s.flush()
            clips: dict[str, Clip] = {}
            for r in rounds:
                for i in range(6):
                    key = f"r{r.index}-c{i}"
                    clips[key] = Clip(experiment_id=exp.id, round_id=r.id, key=key, video_path=f"clips/{key}.mp4",
                                      n_steps=188, fps=30.0, true_return=float(10 * r.index + i))
            for key in ("x-0", "x-1"):  # clips from outside any round (e.g. imported)
                clips[key] = Clip(experiment_id=exp.id, key=key, video_path=f"clips/{key}.mp4", n_steps=188, fps=30.0)
            s.add_all(clips.values())
            s.flush()
            pairs: dict[str, Comparison] = {}
            for r in rounds:
                for p in range(3):
                    a, b = clips[f"r{r.index}-c{2 * p}"], clips[f"r{r.index}-c{2 * p + 1}"]
                    pairs[f"r{r.index}p{p}"] = Comparison(experiment_id=exp.id, clip_a_id=a.id, clip_b_id=b.id,
                                                          round_id=r.id, labels_wanted=2)
            pairs["x"] = Comparison(experiment_id=exp.id, clip_a_id=clips["x-0"].id, clip_b_id=clips["x-1"].id)
            s.add_all(pairs.values())
            s.flush()

            def label(pair: str, who, choice: str, *, swapped: bool = False) -> None:
                c = pairs[pair]
                left, right = (c.clip_b_id, c.clip_a_id) if swapped else (c.clip_a_id, c.clip_b_id)
                s.add(Label(experiment_id=exp.id, comparison_id=c.id, labeller_id=who.id, left_clip_id=left,
                            right_clip_id=right, choice=choice))

            # A: same clip (clip_a), different keys: agree.
            label("r0p0", alice, "left")
            label("r0p0", bob, "right", swapped=True)
            # B: same clip (clip_b), different keys: agree.
            label("r0p1", alice, "right")
            label("r0p1", bob, "left", swapped=True)
            # C: same key, different clips: disagree.
            label("r0p2", alice, "left")
            label("r0p2", bob, "left", swapped=True)
            # D: both "equal": agree.
            label("r1p0", alice, "equal")
            label("r1p0", bob, "equal")
            # E, F: one preference and a skip / can't tell: not a pair labelled twice.
            label("r1p1", alice, "left")
            label("r1p1", bob, "skip")
            label("r2p0", alice, "cant_tell")
            label("r2p0", bob, "right")
            # G: one label only. X: a pair without a round.
            label("r2p1", alice, "right")
            label("x", alice, "left")
            # The pairs with 2 answers (skips do not count) are full; the rest still want labels.
            for key in ("r0p0", "r0p1", "r0p2", "r1p0", "r2p0"):
                pairs[key].labels_done, pairs[key].needs_labels = 2, False
            pairs["x"].labels_done, pairs["x"].needs_labels = 1, False

            for name, round_index, value in METRICS:
                s.add(Metric(experiment_id=exp.id, round_index=round_index, name=name, value=value))
                s.flush()  # ids in list order: "last write wins" is by id
            s.add(WorkerState(experiment_id=exp.id, worker_id="host-1:4242", phase="PPO round 2",
                              progress=0.4, heartbeat_at=now - dt.timedelta(seconds=heartbeat_age_s),
                              lease_until=now + dt.timedelta(seconds=60)))
            return Seeded(exp.id, admin_token, alice_token, bob_token, "clips/r2-c5.mp4",
                          {k: c.id for k, c in clips.items()})
    finally:
        db.dispose()


def set_worker(url: str, experiment_id: int, *, heartbeat_age_s: float, released: bool = False) -> None:
    """Age the heartbeat; ``released`` clears the lock as a cleanly stopping worker does."""
    db = _db(url)
    try:
        with db.session() as s:
            row = s.get(WorkerState, experiment_id)
            row.heartbeat_at = utcnow() - dt.timedelta(seconds=heartbeat_age_s)
            if released:
                row.worker_id, row.lease_until, row.phase = None, None, "stopped (PPO round 2)"
    finally:
        db.dispose()


def api(server: LiveServer, token: str | None = None) -> httpx.Client:
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    return httpx.Client(base_url=server.url + "/api/v1", headers=headers, timeout=30)


@contextmanager
def signed_in(server: LiveServer, token: str) -> Iterator[httpx.Client]:
    """A cookie session, signed in through the token link as a browser would be."""
    with httpx.Client(base_url=server.url, timeout=30) as client:
        response = client.get(f"/t/{token}", follow_redirects=False)
        assert response.status_code == 303, response.text
        assert "preflab_session" in client.cookies
        yield client


def charts(html: str) -> dict[str, ET.Element]:
    """Every inline SVG chart on the page, parsed as XML (so it must be well-formed), by data-chart."""
    found = {}
    for match in re.finditer(r"<svg\b.*?</svg>", html, flags=re.S):
        root = ET.fromstring(match.group(0))
        found[root.get("data-chart")] = root
    return found


def points(svg: ET.Element) -> list[ET.Element]:
    return [c for c in svg.iter(f"{SVG_NS}circle") if c.get("class") == "point"]


def bars(svg: ET.Element) -> list[tuple[str, str]]:
    """(tooltip) of every bar, e.g. 'alice: 8'."""
    return [r.find(f"{SVG_NS}title").text for r in svg.iter(f"{SVG_NS}rect") if r.get("class") == "bar"]


# --- the status and metrics API ---------------------------------------------------------


def test_status_api_reports_worker_round_and_counts(live_server):
    s = seed(live_server.database_url)
    path = f"/experiments/{s.experiment_id}/status"
    with api(live_server) as anonymous:
        assert anonymous.get(path).status_code == 401
    with api(live_server, s.alice_token) as labeller:
        assert labeller.get(path).status_code == 403
        assert labeller.get(f"/experiments/{s.experiment_id}/metrics").status_code == 403
    with api(live_server, s.admin_token) as admin:
        assert admin.get("/experiments/99999/status").status_code == 404
        body = admin.get(path).json()
        assert body["name"] == "hopper-dash" and body["env_id"] == "Hopper-v5" and body["status"] == "active"
        worker = body["worker"]
        assert worker["phase"] == "PPO round 2" and worker["progress"] == pytest.approx(0.4)
        assert worker["worker_id"] == "host-1:4242"
        assert worker["state"] == "alive" and worker["stale"] is False
        assert 4.0 <= worker["heartbeat_age_s"] < 60
        assert body["round"]["index"] == 2 and body["round"]["status"] == "running"
        # 3 rounds x 6 clips + 2 outside rounds; 3 x 3 pairs + 1; 14 labels; pairs still wanting
        # labels: r1p1 (a skip frees its slot), r2p1 (one answer), r1p2 and r2p2 (none).
        assert body["counts"] == {"clips": 20, "comparisons": 10, "labels": 14, "open_pairs": 4, "labellers": 2, "gold_pairs": 0}

        # Killed or hung: it still holds the lock but stopped beating.
        set_worker(live_server.database_url, s.experiment_id, heartbeat_age_s=125)
        worker = admin.get(path).json()["worker"]
        assert worker["state"] == "stale" and worker["stale"] is True
        assert 125 <= worker["heartbeat_age_s"] < 180
        # A clean stop releases the lock: old heartbeat, but nothing is wrong.
        set_worker(live_server.database_url, s.experiment_id, heartbeat_age_s=125, released=True)
        worker = admin.get(path).json()["worker"]
        assert worker["state"] == "stopped" and worker["stale"] is False and worker["worker_id"] is None


def test_metrics_api_returns_what_the_worker_stored(live_server):
    s = seed(live_server.database_url)
    path = f"/experiments/{s.experiment_id}/metrics"
    with api(live_server) as anonymous:
        assert anonymous.get(path).status_code == 401
    with api(live_server, s.admin_token) as admin:
        body = admin.get(path).json()
        assert body["count"] == len(METRICS) == len(body["data"])
        got = sorted((m["name"], m["round_index"], m["value"]) for m in body["data"])
        assert got == sorted(METRICS)
        assert set(body["data"][0]) == {"round_index", "step", "name", "value", "created_at"}
        # Experiment-level rows first, then by round.
        rounds = [m["round_index"] for m in body["data"]]
        assert rounds[:2] == [None, None] and rounds[2:] == sorted(rounds[2:])

        acc = admin.get(path, params={"name": "reward_val_acc"}).json()
        assert [(m["round_index"], m["value"]) for m in acc["data"]] == [(1, 0.55), (1, 0.62), (2, 0.71)]
        assert acc["count"] == 3

        late = admin.get(path, params={"since_round": 2}).json()
        assert late["count"] == sum(1 for _, r, _ in METRICS if r is not None and r >= 2)
        assert {m["round_index"] for m in late["data"]} == {2}

        page = admin.get(path, params={"limit": 5, "offset": 5}).json()
        assert page["count"] == len(METRICS) and len(page["data"]) == 5
        assert admin.get(path, params={"since_round": -1}).status_code == 422
        assert admin.get(path, params={"name": "nope"}).json() == {"data": [], "count": 0}


# --- the dashboard page ---------------------------------------------------------------


def test_dashboard_shows_plots_agreement_worker_and_clip(live_server):
    s = seed(live_server.database_url)
    with signed_in(live_server, s.admin_token) as browser:
        response = browser.get(f"/experiments/{s.experiment_id}/dashboard")
    assert response.status_code == 200
    html = response.text
    assert '<meta http-equiv="refresh" content="15">' in html

    # The description and a labeller's name are text, never markup (also inside the SVG).
    assert "<script>window.__pwned" not in html
    assert "&lt;script&gt;window.__pwned = 1&lt;/script&gt;" in html
    assert "<svg onload" not in html

    plots = charts(html)
    assert set(plots) == {"return", "reward_acc", "reward_loss", "return_corr", "labels_round", "labels_labeller"}
    assert len(points(plots["return"])) == 3  # rounds 0, 1, 2
    ref_lines = [e for e in plots["return"].iter(f"{SVG_NS}line") if e.get("class") == "ref-line"]
    assert sorted(e.find(f"{SVG_NS}title").text for e in ref_lines) == [
        "BC policy (before PPO): 815", "expert (demonstrations): 3,210"
    ]
    assert len([e for e in plots["return"].iter(f"{SVG_NS}polygon") if e.get("class") == "band"]) == 1
    # Round 1 was written twice: one point per round, the later value.
    acc = points(plots["reward_acc"])
    assert [p.find(f"{SVG_NS}title").text.rsplit(": ", 1)[1] for p in acc] == ["0.62", "0.71"]
    assert len(points(plots["reward_loss"])) == 4 and len(points(plots["return_corr"])) == 2

    assert bars(plots["labels_round"]) == ["no round: 1", "0: 6", "1: 4", "2: 3"]
    assert bars(plots["labels_labeller"]) == ["alice: 8", f"{BOB}: 6"]
    axis_texts = [t.text for t in plots["return"].iter(f"{SVG_NS}text")]
    assert "True return of the policy per round" in axis_texts and "round" in axis_texts

    # Agreement: A, B and D agree, C does not; E, F, G and X are not labelled twice.
    match = re.search(r'id="agreement" data-pairs="(\d+)" data-agreed="(\d+)"', html)
    assert match and match.groups() == ("4", "3")
    assert ">75%<" in html and "3 of 4 pairs" in html

    assert "PPO round 2" in html and 'id="worker-progress" max="100" value="40"' in html
    assert 'data-state="alive"' in html and 'id="worker-stale"' not in html
    assert f'<video src="/media/{s.newest_video}"' in html
    assert 'id="experiment-env">Hopper-v5<' in html
    # The settings the worker runs with, resolved, each saying where it comes from.
    table = re.search(r'<table id="settings-table">(.*?)</table>', html, re.S).group(1)
    rows = dict((n, (v, src)) for n, v, src in re.findall(r"<tr><td><code>(\w+)</code></td><td><code>([^<]*)</code></td><td[^>]*>(\w+)</td></tr>", table))
    assert rows["fallen_learned_reward"] == ("-3.0", "preset") and rows["ppo_lr"] == ("0.0001", "preset")
    assert rows["labels"] == ("500", "default") and "teacher" not in rows


def test_dashboard_warns_when_the_heartbeat_is_stale_not_when_stopped(sqlite_live_server):
    server = sqlite_live_server
    s = seed(server.database_url, heartbeat_age_s=600)
    page = f"/experiments/{s.experiment_id}/dashboard"
    with signed_in(server, s.admin_token) as browser:
        html = browser.get(page, params={"refresh": 0}).text
        assert 'data-state="stale"' in html and 'id="worker-stale"' in html
        assert "10 min ago" in html
        assert 'http-equiv="refresh"' not in html

        set_worker(server.database_url, s.experiment_id, heartbeat_age_s=600, released=True)
        html = browser.get(page).text
        assert 'data-state="stopped"' in html and 'id="worker-stopped"' in html and 'id="worker-stale"' not in html
        assert "stopped (PPO round 2)" in html


def test_dashboard_and_index_are_for_admins_only(sqlite_live_server):
    server = sqlite_live_server
    s = seed(server.database_url)
    page = f"/experiments/{s.experiment_id}/dashboard"
    with httpx.Client(base_url=server.url, timeout=30) as anonymous:
        response = anonymous.get(page, follow_redirects=False)
        assert response.status_code == 303 and response.headers["location"].startswith("/login?next=")
    with signed_in(server, s.alice_token) as labeller:
        for path in (page, "/experiments"):
            response = labeller.get(path)
            assert response.status_code == 403 and "Operators only" in response.text
            assert "<svg" not in response.text
    with signed_in(server, s.admin_token) as admin:
        index = admin.get("/experiments")
        assert index.status_code == 200
        assert f'href="/experiments/{s.experiment_id}/dashboard"' in index.text
        assert "PPO round 2" in index.text
        assert "<script>window.__pwned" not in index.text
        assert admin.get("/experiments/99999/dashboard").status_code == 404


def test_empty_experiment_dashboard_says_nothing_happened_yet(sqlite_live_server):
    server = sqlite_live_server
    db = _db(server.database_url)
    try:
        with db.session() as s:
            exp = Experiment(name="fresh", env_id="Humanoid-v5")
            s.add(exp)
            s.flush()
            _, token = create_labeller(s, "op", role="admin")
            exp_id = exp.id
    finally:
        db.dispose()
    with signed_in(server, token) as admin:
        html = admin.get(f"/experiments/{exp_id}/dashboard").text
        status = admin.get(f"/api/v1/experiments/{exp_id}/status").json()
    assert 'data-state="never"' in html and "preflab worker --experiment fresh" in html
    assert "No evaluated round yet" in html and "No labels yet" in html and "No clip rendered yet" in html
    assert all(len(points(svg)) == 0 for svg in charts(html).values())
    assert status["worker"]["state"] == "never" and status["round"] is None
    assert status["counts"] == {"clips": 0, "comparisons": 0, "labels": 0, "open_pairs": 0, "labellers": 0, "gold_pairs": 0}


# --- the SVG charts themselves -------------------------------------------------------


def test_nice_ticks_cover_the_range_with_round_steps():
    assert nice_ticks(0, 1) == [0, 0.2, 0.4, 0.6, 0.8, 1.0]
    ticks = nice_ticks(815.3, 3210)
    assert ticks[0] <= 815.3 and ticks[-1] >= 3210 and ticks == sorted(ticks)
    assert len({round(b - a, 9) for a, b in zip(ticks, ticks[1:])}) == 1
    assert nice_ticks(5, 5)[0] < 5 < nice_ticks(5, 5)[-1]  # a flat line still gets an axis


def test_charts_escape_text_and_stay_well_formed():
    svg = line_chart(
        [Series("<b>policy</b>", [(0, 1.0), (1, 2.0)], spread=[0.5, 0.5])],
        title="a & b <c>",
        x_label="round",
        y_label="y",
        ref_lines=[RefLine("<expert>", 3.0)],
    )
    root = ET.fromstring(str(svg))
    texts = [t.text for t in root.iter(f"{SVG_NS}text")]
    assert "a & b <c>" in texts and "<expert>: 3" in texts and "<b>policy</b> (± std)" in texts
    assert "<b>" not in str(svg)
    assert len(points(root)) == 2
    bar = ET.fromstring(str(bar_chart([("x<y", 3)], title="t", x_label="x", y_label="n")))
    assert bars(bar) == ["x<y: 3"]


# --- in a real browser -----------------------------------------------------------------


def render_clip(path: Path) -> None:
    """A real 1.5 s Hopper-v5 MP4 (random actions), rendered by the trainer's renderer."""
    import numpy as np
    import torch

    from trainer.render import render_segment
    from trainer.rollout import collect_segments

    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    segment = collect_segments(lambda obs: rng.uniform(-0.6, 0.6, (len(obs), 3)), "Hopper-v5", 1, seed=0)[0]
    path.parent.mkdir(parents=True, exist_ok=True)
    render_segment(segment, path)


@pytest.mark.browser
def test_dashboard_in_chromium_screenshot(sqlite_live_server):
    chromium = Path("/usr/bin/chromium")
    if not chromium.exists():
        pytest.skip("/usr/bin/chromium not found: install Debian's Chromium with `apt-get install -y chromium`")
    from playwright.sync_api import sync_playwright

    server = sqlite_live_server
    s = seed(server.database_url)
    render_clip(server.data_dir / s.newest_video)
    artifacts = Path(__file__).resolve().parents[2] / "test-artifacts"
    artifacts.mkdir(exist_ok=True)
    with sync_playwright() as p:
        browser = p.chromium.launch(
            executable_path=str(chromium),
            # Headless Chromium blocks even muted autoplay, which desktop browsers allow.
            args=["--no-sandbox", "--disable-gpu", "--disable-background-networking",
                  "--autoplay-policy=no-user-gesture-required"],
            headless=True,
        )
        try:
            page = browser.new_page(viewport={"width": 1360, "height": 900})
            errors: list[str] = []
            page.on("pageerror", lambda exc: errors.append(str(exc)))
            page.on("console", lambda msg: errors.append(msg.text) if msg.type == "error" and "media" not in msg.text else None)
            page.goto(f"{server.url}/t/{s.admin_token}?next=/experiments/{s.experiment_id}/dashboard%3Frefresh%3D0")
            page.wait_for_selector("#chart-return svg")
            assert page.url.endswith(f"/experiments/{s.experiment_id}/dashboard?refresh=0")
            # The description renders as text, and its script never ran.
            assert "<script>" in page.inner_text("#experiment-description")
            assert page.evaluate("() => window.__pwned") is None
            # The charts are laid out at a readable size.
            box = page.locator("#chart-return svg").bounding_box()
            assert box and box["width"] >= 500 and box["height"] >= 250
            assert page.locator("#chart-return circle.point").count() == 3
            assert page.inner_text("#agreement-share") == "75%"
            # The newest policy's clip really plays (served by /media with the session cookie).
            page.wait_for_function(
                "() => { const v = document.querySelector('#newest-clip video');"
                " return v && v.readyState >= 3 && !v.paused && v.currentTime > 0; }"
            )
            page.screenshot(path=str(artifacts / "dashboard.png"), full_page=True)
            assert not [e for e in errors if "Content Security Policy" in e], errors
        finally:
            browser.close()
