"""Crowd cells on the product path (``trainer.bench.crowd``): the operator who marks gold
pairs, and a grid cell labelled by ten labellers over REST."""

from __future__ import annotations

import json

import httpx
import numpy as np
import pytest

from tests.conftest import make_admin
from tests.trainer.bench.grid_support import csv_rows, flat_text, run_bench
from trainer.bench.cells import cell_dir
from trainer.bench.crowd import CROWDS, GoldOperator, member_names
from trainer.bench.grid import Cell, load_spec


def test_the_operator_marks_only_unanswered_pairs_whose_answer_is_clear(live_server):
    admin = make_admin(live_server.database_url)
    headers = {"Authorization": f"Bearer {admin}"}
    with httpx.Client(base_url=f"{live_server.url}/api/v1", headers=headers, timeout=30) as c:
        exp = c.post("/experiments", json={"name": "ops", "env_id": "Hopper-v5"}).raise_for_status().json()["id"]
        returns = [100.0, 140.0, 100.0, 104.0, 90.0, 150.0, 160.0, 120.0]  # gaps 40, 4 (in doubt), 60, 40
        clips = [{"key": f"c{i}", "video_path": f"clips/c{i}.mp4", "n_steps": 45, "fps": 30, "true_return": r}
                 for i, r in enumerate(returns)]  # fmt: skip
        ids = [d["id"] for d in c.post(f"/experiments/{exp}/clips", json={"clips": clips}).raise_for_status().json()["data"]]
        ret = dict(zip(ids, returns))
        pairs = [{"clip_a_id": ids[2 * k], "clip_b_id": ids[2 * k + 1]} for k in range(3)]
        made = c.post(f"/experiments/{exp}/comparisons", json={"comparisons": pairs}).raise_for_status().json()["data"]
        # The third pair is answered before the operator looks.
        ann = c.post("/labellers", json={"name": "ann"}).raise_for_status().json()["token"]
        mine = {"Authorization": f"Bearer {ann}"}
        while (a := c.get(f"/experiments/{exp}/next", headers=mine).json()["assignment"])["comparison_id"] != made[2]["id"]:
            c.post("/labels", json={"assignment_id": a["assignment_id"], "choice": "skip"}, headers=mine)
        c.post("/labels", json={"assignment_id": a["assignment_id"], "choice": "left"}, headers=mine).raise_for_status()
    operator = GoldOperator(live_server.url, exp, admin, lambda cid: np.array([ret[cid]]), share=1.0, seed=0)
    try:
        assert operator.step() == 1 and operator.marked == [made[0]["id"]]
        with httpx.Client(base_url=f"{live_server.url}/api/v1", headers=headers, timeout=30) as c:
            c.post(f"/experiments/{exp}/comparisons",
                   json={"comparisons": [{"clip_a_id": ids[6], "clip_b_id": ids[7]}]}).raise_for_status()  # fmt: skip
        assert operator.step() == 1  # only the new pair is looked at
        with httpx.Client(base_url=f"{live_server.url}/api/v1", headers=headers, timeout=30) as c:
            gold = c.get(f"/experiments/{exp}/comparisons", params={"gold_only": True}).json()["data"]
        assert [(g["clip_a_id"], g["gold"]["better_clip_id"]) for g in gold] == [(ids[0], ids[1]), (ids[6], ids[6])]
    finally:
        operator.close()


@pytest.mark.slow
def test_a_crowd_cell_labels_through_ten_labellers_and_reports_their_flags(tmp_path):
    out = tmp_path / "crowd"
    args = ("--methods", "default", "--regimes", "bundled", "--teachers", "crowd-3bad")
    refused = run_bench(out, *args)
    assert refused.exit_code == 2 and "product path only" in flat_text(refused)
    result = run_bench(out, *args, "--path", "product", "--labels", "20")
    assert result.exit_code == 0, result.output
    directory = cell_dir(out, load_spec(out), Cell("Hopper-v5", "default", "bundled", "crowd-3bad", 20, 0))
    assert json.loads((directory / "config.json").read_text())["labels_per_pair"] == 2
    labels = csv_rows(directory / "labels.csv")
    assert len({row["labeller_id"] for row in labels}) >= 3  # answers from several members
    report = json.loads((directory / "crowd.json").read_text())
    names = member_names(CROWDS["crowd-3bad"])
    assert report["careless"] == ["07-random", "08-left", "09-flipper"]
    assert {row["name"] for row in report["labellers"]} <= set(names)
    assert sum(row["labels"] for row in report["labellers"]) >= 20


def test_the_report_says_how_often_the_gold_answers_are_the_true_returns(live_server):
    from trainer.bench.crowd import gold_agreement

    admin = make_admin(live_server.database_url)
    headers = {"Authorization": f"Bearer {admin}"}
    with httpx.Client(base_url=f"{live_server.url}/api/v1", headers=headers, timeout=30) as c:
        exp = c.post("/experiments", json={"name": "gold-check", "env_id": "Hopper-v5"}).raise_for_status().json()["id"]
        returns = [100.0, 140.0, 100.0, 60.0, 80.0, 90.0, 70.0, 75.0]
        clips = [{"key": f"c{i}", "video_path": f"clips/c{i}.mp4", "n_steps": 45, "fps": 30, "true_return": r}
                 for i, r in enumerate(returns)]  # fmt: skip
        ids = [d["id"] for d in c.post(f"/experiments/{exp}/clips", json={"clips": clips}).raise_for_status().json()["data"]]
        ret = dict(zip(ids, returns))
        pairs = [
            {"clip_a_id": ids[0], "clip_b_id": ids[1], "gold": {"better_clip_id": ids[1]}},  # the true return's answer
            {"clip_a_id": ids[2], "clip_b_id": ids[3], "gold": {"better_clip_id": ids[3]}},  # the other way
            {"clip_a_id": ids[4], "clip_b_id": ids[5], "gold": {"equal": True}},  # not counted
            {"clip_a_id": ids[6], "clip_b_id": ids[7]},  # not gold
        ]
        c.post(f"/experiments/{exp}/comparisons", json={"comparisons": pairs}).raise_for_status()
        got = gold_agreement(c, exp, lambda cid: np.array([ret[cid]]))
    assert got == {"pairs": 3, "agree_true_return": 0.5}
