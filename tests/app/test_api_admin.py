"""Admin endpoints: experiments, labellers and tokens, bulk clips and comparisons, OpenAPI."""

from __future__ import annotations

import datetime as dt

import pytest
from sqlalchemy import func, select

from app.models import Clip, Comparison, Labeller
from tests.app.api_support import add_labeller, bearer, client, opened


@pytest.fixture
def admin(migrated_url, tmp_path):
    admin_id, token = add_labeller(migrated_url, "root", "admin")
    with client(migrated_url, tmp_path / "data") as c:
        yield c, bearer(token), migrated_url, admin_id


def clip(key: str, **over) -> dict:
    return {"key": key, "video_path": f"clips/{key}.mp4", "segment_path": f"segments/{key}.npz", "n_steps": 45,
            "fps": 30, "true_return": 1.5, "round_index": 0, **over}


def new_experiment(c, h, name="hop") -> int:
    r = c.post("/api/v1/experiments", json={"name": name, "env_id": "Hopper-v5", "description": "Hop forward.",
                                             "config": {"segment_seconds": 1.5}}, headers=h)
    assert r.status_code == 201, r.text
    return r.json()["id"]


def test_experiment_create_read_update(admin):
    c, h, _, _ = admin
    exp = new_experiment(c, h)
    assert c.post("/api/v1/experiments", json={"name": "hop", "env_id": "Hopper-v5"}, headers=h).status_code == 409
    got = c.get(f"/api/v1/experiments/{exp}", headers=h).json()
    assert got["config"] == {"segment_seconds": 1.5} and got["status"] == "active"
    r = c.patch(f"/api/v1/experiments/{exp}", json={"status": "paused", "description": "Hop, fast."}, headers=h)
    assert r.status_code == 200 and r.json()["status"] == "paused" and r.json()["description"] == "Hop, fast."
    assert c.patch(f"/api/v1/experiments/{exp}", json={"status": "sleeping"}, headers=h).status_code == 422
    assert c.patch(f"/api/v1/experiments/{exp}", json={"description": None}, headers=h).status_code == 422
    assert c.get("/api/v1/experiments/12345", headers=h).status_code == 404
    # A NUL byte, which PostgreSQL's text cannot store, is a 422 on both backends (it was a
    # 500 on PostgreSQL); nothing is stored.
    for body in ({"name": "nul", "env_id": "Hop\x00per-v5"}, {"name": "nul", "env_id": "Hopper-v5", "description": "a\x00b"}):
        assert c.post("/api/v1/experiments", json=body, headers=h).status_code == 422
    assert c.patch(f"/api/v1/experiments/{exp}", json={"description": "a\x00b"}, headers=h).status_code == 422
    assert "nul" not in [e["name"] for e in c.get("/api/v1/experiments", headers=h).json()["data"]]
    # An env the worker cannot train is refused when sent, naming the nearest known one.
    for env_id, said in (("Hoper-v5", "(did you mean 'Hopper-v5'?)"), ("CartPole-v1", "'CartPole-v1' is not a MuJoCo env")):
        r = c.post("/api/v1/experiments", json={"name": "odd-env", "env_id": env_id}, headers=h)
        assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "env_id"], r.text
        assert said in r.json()["detail"][0]["msg"] and "Walker2d-v5" in r.json()["detail"][0]["msg"]
    assert "odd-env" not in [e["name"] for e in c.get("/api/v1/experiments", headers=h).json()["data"]]


def test_a_config_the_worker_would_refuse_is_refused_when_sent(admin):
    """Create and update check the trainer settings as the worker will: an unknown name,
    a wrong type or an out-of-range value is a 422 that names it, and nothing changes."""
    c, h, url, _ = admin
    exp = new_experiment(c, h)
    for config, says in (
        ({"strategy": "uniform"}, "unknown setting(s) strategy"),
        ({"labels_per_round": 30}, "replaced by labels, the run's budget"),
        ({"bc_floor": 2}, "bc_floor: Input should be less than or equal to 1"),
        ({"n_envs": 0}, "n_envs: Input should be greater than or equal to 1"),
        ({"ppo_lr": "fast"}, "ppo_lr: Input should be a valid number"),
        ({"skip_fallen_windows": "yes"}, "skip_fallen_windows: Input should be a valid boolean"),
        ({"labels": 5}, "fewer than one per round"),
        ({"env_id": "Humanoid-v5"}, "cannot be set on an experiment"),
    ):
        r = c.post("/api/v1/experiments", json={"name": "odd", "env_id": "Hopper-v5", "config": config}, headers=h)
        assert r.status_code == 422 and says in r.json()["detail"][0]["msg"], r.text
        assert r.json()["detail"][0]["loc"] == ["body", "config"]
        r = c.patch(f"/api/v1/experiments/{exp}", json={"config": config, "description": "changed"}, headers=h)
        assert r.status_code == 422 and says in r.json()["detail"][0]["msg"], r.text
    got = c.get(f"/api/v1/experiments/{exp}", headers=h).json()
    assert got["config"] == {"segment_seconds": 1.5} and got["description"] == "Hop forward."
    assert [e["name"] for e in c.get("/api/v1/experiments", headers=h).json()["data"]] == ["hop"]
    ok = c.patch(f"/api/v1/experiments/{exp}", json={"config": {"bc_floor": 0.5, "fallen_learned_reward": "learned"}}, headers=h)
    assert ok.status_code == 200 and ok.json()["config"] == {"bc_floor": 0.5, "fallen_learned_reward": "learned"}


def test_labeller_tokens_are_shown_once_rotate_and_revoke(admin):
    c, h, url, admin_id = admin
    r = c.post("/api/v1/labellers", json={"name": "ann"}, headers=h)
    assert r.status_code == 201
    ann = r.json()
    assert ann["role"] == "labeller" and len(ann["token"]) >= 24
    # The admin is told when the token and its link stop working (30 days by default).
    created = dt.datetime.fromisoformat(ann["created_at"].replace("Z", "+00:00"))
    expires = dt.datetime.fromisoformat(ann["token_expires_at"].replace("Z", "+00:00"))
    assert dt.timedelta(days=29, hours=23) < expires - created <= dt.timedelta(days=30, minutes=1)
    with opened(url) as db, db.read_session() as s:
        stored = s.scalar(select(Labeller.token_hash).where(Labeller.name == "ann"))
    assert ann["token"] not in stored and len(stored) == 64  # a hash, not the token
    assert c.post("/api/v1/labellers", json={"name": "ann"}, headers=h).status_code == 409
    assert c.get("/api/v1/me", headers=bearer(ann["token"])).json()["name"] == "ann"
    assert "token" not in c.get("/api/v1/labellers", headers=h).json()["data"][0]

    new = c.post(f"/api/v1/labellers/{ann['id']}/token", headers=h).json()["token"]
    assert c.get("/api/v1/me", headers=bearer(ann["token"])).status_code == 401
    assert c.get("/api/v1/me", headers=bearer(new)).status_code == 200

    assert c.patch(f"/api/v1/labellers/{ann['id']}", json={"active": False}, headers=h).json()["active"] is False
    assert c.get("/api/v1/me", headers=bearer(new)).status_code == 401
    assert c.patch(f"/api/v1/labellers/{admin_id}", json={"active": False}, headers=h).status_code == 409
    assert c.post(f"/api/v1/labellers/999/token", headers=h).status_code == 404


def test_clips_bulk_insert_is_idempotent_and_pages(admin):
    c, h, url, _ = admin
    exp = new_experiment(c, h)
    body = {"clips": [clip(f"r0-{i}") for i in range(5)]}
    first = c.post(f"/api/v1/experiments/{exp}/clips", json=body, headers=h).json()
    assert first["created"] == 5 and first["data"][0]["round_index"] == 0
    again = c.post(f"/api/v1/experiments/{exp}/clips", json={"clips": body["clips"] + [clip("r0-5")]}, headers=h).json()
    assert again["created"] == 1
    assert [d["id"] for d in again["data"][:5]] == [d["id"] for d in first["data"]]
    page = c.get(f"/api/v1/experiments/{exp}/clips?offset=2&limit=3", headers=h).json()
    assert page["count"] == 6 and [d["key"] for d in page["data"]] == ["r0-2", "r0-3", "r0-4"]
    assert page["data"][0]["true_return"] == 1.5
    with opened(url) as db, db.read_session() as s:
        assert s.scalar(select(func.count()).select_from(Clip)) == 6


@pytest.mark.parametrize(
    "path",
    ["../secret.mp4", "clips/../../etc/passwd", "/etc/passwd", "C:/x.mp4", "clips\\x.mp4", "", "clips/\x00.mp4", "."],
)
def test_clip_paths_must_stay_inside_the_data_dir(admin, path):
    c, h, url, _ = admin
    exp = new_experiment(c, h)
    r = c.post(f"/api/v1/experiments/{exp}/clips", json={"clips": [clip("ok"), clip("bad", video_path=path)]}, headers=h)
    assert r.status_code == 422, r.text
    r2 = c.post(f"/api/v1/experiments/{exp}/clips", json={"clips": [clip("bad", segment_path=path)]}, headers=h)
    assert r2.status_code == 422
    with opened(url) as db, db.read_session() as s:
        assert s.scalar(select(func.count()).select_from(Clip)) == 0


def test_clip_paths_are_normalised(admin):
    c, h, _, _ = admin
    exp = new_experiment(c, h)
    r = c.post(f"/api/v1/experiments/{exp}/clips", json={"clips": [clip("a", video_path="./clips//a.mp4")]}, headers=h)
    assert r.json()["data"][0]["video_path"] == "clips/a.mp4"


def test_comparisons_bulk_idempotent_either_order_and_validated(admin):
    c, h, url, _ = admin
    exp = new_experiment(c, h)
    other = new_experiment(c, h, "other")
    ids = [d["id"] for d in c.post(f"/api/v1/experiments/{exp}/clips", json={"clips": [clip(f"k{i}") for i in range(4)]}, headers=h).json()["data"]]
    foreign = c.post(f"/api/v1/experiments/{other}/clips", json={"clips": [clip("f")]}, headers=h).json()["data"][0]["id"]
    pairs = [{"clip_a_id": ids[0], "clip_b_id": ids[1], "priority": 2.5, "labels_wanted": 3, "round_index": 1},
             {"clip_a_id": ids[2], "clip_b_id": ids[3], "gold": {"better_clip_id": ids[3]}}]
    # A gold pair needs its known answer, and the better clip must be one of the pair's.
    for gold in ({"is_gold": True}, {"gold": {"better_clip_id": ids[0]}}, {"gold": {}},
                 {"gold": {"better_clip_id": ids[3], "equal": True}}):
        r = c.post(f"/api/v1/experiments/{exp}/comparisons", json={"comparisons": [{"clip_a_id": ids[2], "clip_b_id": ids[3], **gold}]}, headers=h)
        assert r.status_code == 422, (gold, r.text)
    r = c.post(f"/api/v1/experiments/{exp}/comparisons", json={"comparisons": pairs}, headers=h)
    assert r.status_code == 201 and r.json()["created"] == 2
    first = r.json()["data"]
    assert first[0]["labels_wanted"] == 3 and first[0]["round_index"] == 1 and first[0]["gold"] is None
    assert first[1]["is_gold"] is True and first[1]["gold"] == {"better_clip_id": ids[3], "equal": False}
    flipped = [{"clip_a_id": ids[1], "clip_b_id": ids[0]}]
    r = c.post(f"/api/v1/experiments/{exp}/comparisons", json={"comparisons": flipped}, headers=h)
    assert r.json()["created"] == 0 and r.json()["data"][0]["id"] == first[0]["id"]

    bad = c.post(f"/api/v1/experiments/{exp}/comparisons", json={"comparisons": [{"clip_a_id": ids[0], "clip_b_id": foreign}]}, headers=h)
    assert bad.status_code == 422
    # FastAPI's own 422 shape, as the OpenAPI schema promises: a list of {loc, msg, type}.
    (error,) = bad.json()["detail"]
    assert error["loc"] == ["body", "comparisons"] and str(foreign) in error["msg"] and "insert the clips first" in error["msg"]
    same = c.post(f"/api/v1/experiments/{exp}/comparisons", json={"comparisons": [{"clip_a_id": ids[0], "clip_b_id": ids[0]}]}, headers=h)
    assert same.status_code == 422
    zero = c.post(f"/api/v1/experiments/{exp}/comparisons", json={"comparisons": [{"clip_a_id": ids[0], "clip_b_id": ids[2], "labels_wanted": 0}]}, headers=h)
    assert zero.status_code == 422
    listed = c.get(f"/api/v1/experiments/{exp}/comparisons?open_only=true", headers=h).json()
    assert listed["count"] == 2
    with opened(url) as db, db.read_session() as s:
        assert s.scalar(select(func.count()).select_from(Comparison)) == 2


def test_openapi_documents_every_route_with_tags(admin):
    c, _, _, _ = admin
    assert c.get("/docs").status_code == 200
    spec = c.get("/openapi.json").json()
    ops = [(p, m, op) for p, item in spec["paths"].items() for m, op in item.items()]
    api = [(p, m, op) for p, m, op in ops if p.startswith("/api/v1")]
    assert len(api) >= 20
    for path, method, op in api:
        assert op.get("tags"), (path, method)
        assert op.get("description") and "\n" not in op["description"].strip(), (path, method)
    assert "/api/v1/labels/export" in spec["paths"]
