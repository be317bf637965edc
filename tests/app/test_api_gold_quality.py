"""Gold pairs and labeller quality through the API: in-process on SQLite and PostgreSQL, and
a simulated crowd of four over real HTTP (uvicorn) on both."""

from __future__ import annotations

import random
import re
from collections import Counter, defaultdict

import httpx
import pytest
from sqlalchemy import select

from app.models import Comparison, Label
from tests.app.api_support import bearer, experiment, opened
from tests.conftest import make_admin


def test_marking_gold_and_refusals(api):
    c, admin, ann, url = api
    exp, pairs = experiment(c, admin, 3)
    other, others = experiment(c, admin, 1, name="other")
    p = pairs[0]
    gold_url = f"/api/v1/experiments/{exp}/comparisons/{p['id']}/gold"
    r = c.put(gold_url, json={"better_clip_id": p["clip_b_id"]}, headers=admin)
    assert r.status_code == 200 and r.json()["is_gold"] and r.json()["gold"] == {"better_clip_id": p["clip_b_id"], "equal": False}
    r = c.put(gold_url, json={"equal": True}, headers=admin)  # the answer can be changed
    assert r.json()["gold"] == {"better_clip_id": None, "equal": True}
    for body in ({}, {"better_clip_id": p["clip_a_id"], "equal": True}, {"better_clip_id": others[0]["clip_a_id"]},
                 {"better_clip_id": "left"}):
        r = c.put(gold_url, json=body, headers=admin)
        assert r.status_code == 422, (body, r.text)
    assert "is not in comparison" in c.put(gold_url, json={"better_clip_id": others[0]["clip_a_id"]}, headers=admin).text
    # Unknown comparison, one of another experiment, unknown experiment: 404. A labeller: 403.
    assert c.put(f"/api/v1/experiments/{exp}/comparisons/999999/gold", json={"equal": True}, headers=admin).status_code == 404
    assert c.put(f"/api/v1/experiments/{exp}/comparisons/{others[0]['id']}/gold", json={"equal": True}, headers=admin).status_code == 404
    assert c.put(f"/api/v1/experiments/999999/comparisons/{p['id']}/gold", json={"equal": True}, headers=admin).status_code == 404
    assert c.put(gold_url, json={"equal": True}, headers=ann).status_code == 403
    assert c.delete(gold_url, headers=ann).status_code == 403
    listed = c.get(f"/api/v1/experiments/{exp}/comparisons", params={"gold_only": True}, headers=admin).json()
    assert [x["id"] for x in listed["data"]] == [p["id"]] and listed["data"][0]["gold"]["equal"] is True
    with opened(url) as db, db.read_session() as s:  # the refusals changed nothing
        assert s.get(Comparison, p["id"]).gold_answer == "equal"
        assert s.get(Comparison, others[0]["id"]).is_gold is False
    r = c.delete(gold_url, headers=admin)
    assert r.status_code == 200 and r.json()["is_gold"] is False and r.json()["gold"] is None
    assert c.get(f"/api/v1/experiments/{exp}/comparisons", params={"gold_only": True}, headers=admin).json()["count"] == 0
    status = c.get(f"/api/v1/experiments/{exp}/status", headers=admin).json()
    assert status["counts"]["gold_pairs"] == 0 and status["counts"]["open_pairs"] == 3


def test_a_labeller_cannot_tell_a_gold_pair_and_quality_scores_it(api):
    c, admin, ann, _ = api
    exp, pairs = experiment(c, admin, 2, config={"gold_rate": 1.0})
    gold, plain = pairs
    c.put(f"/api/v1/experiments/{exp}/comparisons/{gold['id']}/gold", json={"better_clip_id": gold["clip_b_id"]},
          headers=admin).raise_for_status()
    first = c.get(f"/api/v1/experiments/{exp}/next", headers=ann).json()
    assert first["assignment"]["comparison_id"] == gold["id"]  # gold_rate 1: the gold pair first
    assert "gold" not in c.get(f"/api/v1/experiments/{exp}/queue", headers=ann).text.lower()
    a = first["assignment"]
    assert c.post("/api/v1/labels", json={"assignment_id": a["assignment_id"], "choice": "best"}, headers=ann).status_code == 422
    chosen = "left" if a["left"]["clip_id"] == gold["clip_b_id"] else "right"  # the known answer, wherever it is shown
    label = c.post("/api/v1/labels", json={"assignment_id": a["assignment_id"], "choice": chosen, "response_ms": 1500},
                   headers=ann)
    assert label.status_code == 201 and "gold" not in label.text.lower()
    again = c.post("/api/v1/labels", json={"assignment_id": a["assignment_id"], "choice": "equal"}, headers=ann)
    assert again.status_code == 409  # answered once; a different second answer is refused as for any pair
    second = c.get(f"/api/v1/experiments/{exp}/next", headers=ann).json()
    assert second["assignment"]["comparison_id"] == plain["id"]  # never the gold pair again
    assert set(second["assignment"]) == set(a) and set(second) == set(first)  # the same shape
    c.post("/api/v1/labels", json={"assignment_id": second["assignment"]["assignment_id"], "choice": "skip"}, headers=ann)
    assert c.get(f"/api/v1/experiments/{exp}/next", headers=ann).json()["assignment"] is None

    assert c.get(f"/api/v1/experiments/{exp}/labellers/quality", headers=ann).status_code == 403
    assert c.get("/api/v1/experiments/999999/labellers/quality", headers=admin).status_code == 404
    q = c.get(f"/api/v1/experiments/{exp}/labellers/quality", headers=admin).json()
    (row,) = q["data"]
    assert row["name"] == "ann" and row["labels"] == 2 and row["answered"] == 1
    assert (row["gold_answered"], row["gold_correct"], row["gold_accuracy"]) == (1, 1, 1.0)
    assert row["agreement"] is None and row["shared_pairs"] == 0 and row["kappa_mean"] is None
    assert row["skip_share"] == 0.5 and row["median_response_ms"] == 1500.0
    assert row["reliability"] == pytest.approx(5 / 6) and row["flagged"] is False  # Beta(4, 1) + one right
    assert q["alpha"] is None and q["alpha_pairs"] == 0 and q["kappas"] == [] and "Beta(4 + right" in q["rule"]


# --- a simulated crowd over HTTP --------------------------------------------------------

N_GOLD, N_SHARED = 20, 60


def answer_as(kind: str, assignment: dict, returns: dict[int, float], rng: random.Random, n: int) -> str:
    """oracle: the clip with the higher true return; noisy: the oracle, but every 10th answer
    flipped; flipper: always the other clip; random: left, right or equal at random."""
    if kind == "random":
        return rng.choice(["left", "right", "equal"])
    best = "left" if returns[assignment["left"]["clip_id"]] > returns[assignment["right"]["clip_id"]] else "right"
    other = "right" if best == "left" else "left"
    if kind == "flipper" or (kind == "noisy" and n % 10 == 9):
        return other
    return best


def test_four_labellers_over_http_the_random_and_the_flipping_ones_are_flagged(live_server):
    admin = bearer(make_admin(live_server.database_url))
    kinds = {"olga": "oracle", "nils": "noisy", "rory": "random", "fred": "flipper"}
    with httpx.Client(base_url=live_server.url, headers=admin, timeout=30) as c:
        exp = c.post("/api/v1/experiments", json={"name": "crowd", "env_id": "Hopper-v5", "config": {"gold_rate": 0.5}})
        exp = exp.raise_for_status().json()["id"]
        order = random.Random(5).sample(range(2 * (N_GOLD + N_SHARED)), 2 * (N_GOLD + N_SHARED))  # distinct returns
        clips = [{"key": f"c{i}", "video_path": f"clips/c{i}.mp4", "n_steps": 45, "fps": 30, "true_return": float(order[i])}
                 for i in range(2 * (N_GOLD + N_SHARED))]
        made = c.post(f"/api/v1/experiments/{exp}/clips", json={"clips": clips}).raise_for_status().json()["data"]
        returns = {d["id"]: d["true_return"] for d in made}
        ids = [d["id"] for d in made]
        golds = [{"clip_a_id": ids[2 * i], "clip_b_id": ids[2 * i + 1],
                  "gold": {"better_clip_id": max(ids[2 * i], ids[2 * i + 1], key=returns.__getitem__)}}
                 for i in range(N_GOLD)]
        shared = [{"clip_a_id": ids[2 * i], "clip_b_id": ids[2 * i + 1], "labels_wanted": 4}
                  for i in range(N_GOLD, N_GOLD + N_SHARED)]
        c.post(f"/api/v1/experiments/{exp}/comparisons", json={"comparisons": golds + shared}).raise_for_status()
        tokens = {name: c.post("/api/v1/labellers", json={"name": name}).raise_for_status().json()["token"] for name in kinds}

    handed: dict[str, list[int]] = defaultdict(list)
    for name, kind in kinds.items():
        rng = random.Random(name)
        with httpx.Client(base_url=live_server.url, headers=bearer(tokens[name]), timeout=30) as c:
            while (a := c.get(f"/api/v1/experiments/{exp}/next").raise_for_status().json()["assignment"]) is not None:
                handed[name].append(a["comparison_id"])
                choice = answer_as(kind, a, returns, rng, len(handed[name]))
                r = c.post("/api/v1/labels", json={"assignment_id": a["assignment_id"], "choice": choice,
                                                   "response_ms": 1000 + len(handed[name])})
                assert r.status_code == 201, r.text

    with opened(live_server.database_url) as db, db.read_session() as s:
        gold_ids = set(s.scalars(select(Comparison.id).where(Comparison.is_gold == True)))  # noqa: E712
        per_pair = Counter(s.scalars(select(Label.comparison_id)))
        who = defaultdict(set)
        for cid, lid in s.execute(select(Label.comparison_id, Label.labeller_id)):
            who[cid].add(lid)
    # Overlap: every shared pair went to all four, each once; every gold pair at most once each.
    assert all(per_pair[cid] == 4 and len(who[cid]) == 4 for cid in per_pair if cid not in gold_ids)
    assert len([cid for cid in per_pair if cid not in gold_ids]) == N_SHARED
    assert all(len(h) == len(set(h)) for h in handed.values())
    assert all(sum(cid in gold_ids for cid in h) >= 8 for h in handed.values()), {n: len(h) for n, h in handed.items()}

    with httpx.Client(base_url=live_server.url, headers=admin, timeout=30) as c:
        q = c.get(f"/api/v1/experiments/{exp}/labellers/quality").raise_for_status().json()
    rows = {row["name"]: row for row in q["data"]}
    assert {n for n, row in rows.items() if row["flagged"]} == {"rory", "fred"}, rows
    assert rows["olga"]["gold_accuracy"] == 1.0 and rows["fred"]["gold_accuracy"] == 0.0
    # Seen: olga and nils about 0.9, rory 0.5-0.6 (a coin scores 0.5: an equal answer against
    # a better clip counts half), fred about 0.1; the flag is below 0.63.
    assert min(rows["olga"]["reliability"], rows["nils"]["reliability"]) > rows["rory"]["reliability"] > rows["fred"]["reliability"]
    assert all(row["shared_pairs"] >= N_SHARED and row["median_response_ms"] is not None for row in rows.values())
    ids_by_name = {n: row["labeller_id"] for n, row in rows.items()}
    kappa = {frozenset((k["labeller_a_id"], k["labeller_b_id"])): k["kappa"] for k in q["kappas"]}
    assert len(kappa) == 6  # every two labellers share at least 30 pairs
    assert kappa[frozenset((ids_by_name["olga"], ids_by_name["nils"]))] > 0.5
    # Always opposite: p_o = 0, so kappa = -p_e / (1 - p_e), -1 only if clip_a and clip_b win equally often.
    assert kappa[frozenset((ids_by_name["olga"], ids_by_name["fred"]))] < -0.5
    assert -1.0 <= q["alpha"] < 0.5 and q["alpha_pairs"] >= N_SHARED
    # The export says what the reward fit makes of each label: the flagged labellers' weigh 0
    # (left out by default), the good ones' by their reliability; every label is still there.
    with httpx.Client(base_url=live_server.url, headers=admin, timeout=30) as c:
        exported = c.get("/api/v1/labels/export", params={"experiment_id": exp, "format": "json"}).raise_for_status().json()
    assert len(exported) == sum(len(h) for h in handed.values())
    weight = {n: {r["weight"] for r in exported if r["labeller"] == n} for n in kinds}
    flagged = {n: {r["labeller_flagged"] for r in exported if r["labeller"] == n} for n in kinds}
    assert weight["rory"] == weight["fred"] == {0.0} and flagged["rory"] == flagged["fred"] == {True}
    assert flagged["olga"] == flagged["nils"] == {False}
    assert all(len(w) == 1 and 0.0 < next(iter(w)) for w in (weight["olga"], weight["nils"]))
    assert next(iter(weight["olga"])) == pytest.approx((2 * rows["olga"]["reliability"] - 1) / 0.6, abs=1e-5)
    assert rows["rory"]["weight"] == rows["fred"]["weight"] == 0.0
    assert rows["olga"]["weight"] == pytest.approx(next(iter(weight["olga"])), abs=1e-5)
    # The dashboard's labeller table says the same, flagged labellers first.
    with httpx.Client(base_url=live_server.url, timeout=30) as browser:
        assert browser.get(f"/t/{admin['Authorization'].split()[1]}", follow_redirects=False).status_code == 303
        page = browser.get(f"/experiments/{exp}/dashboard", params={"refresh": 0})
    assert page.status_code == 200
    table = page.text[page.text.index('id="labeller-quality"'):page.text.index("</table>", page.text.index('id="labeller-quality"'))]
    shown = re.findall(r'data-labeller="(\w+)" data-flagged="(\w+)"', table)
    assert sorted(shown[:2]) == [("fred", "true"), ("rory", "true")] and sorted(shown[2:]) == [("nils", "false"), ("olga", "false")]
    assert table.count("<strong>flagged</strong>: reliability") == 2
    assert "weight in fit" in table
    assert f'id="count-gold">{N_GOLD}<' in page.text and "Krippendorff" in page.text
