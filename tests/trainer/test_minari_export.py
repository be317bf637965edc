"""``preflab export --format minari``: an experiment's labelled clips and labels as a Minari
dataset (trainer/minari_export.py), loaded back with Minari itself."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from app.assignment import next_assignments
from app.contract.layout import experiment_dir, segments_dir
from app.export import ExportFilter, iter_rows
from app.gold import mark_gold
from app.labelling import submit_label
from app.models import Clip, Comparison, Experiment
from app.settings import get_settings
from tests.app.api_support import add_labeller, opened
from tests.trainer.conftest import linear_policy
from trainer.rollout import collect_segments
from trainer.types import Segment

minari = pytest.importorskip("minari")
runner = CliRunner()
DATASET = "preflab/hop/prefs-v0"


def preflab(*args: str):  # type: ignore[no-untyped-def]
    from preflab.cli import app

    return runner.invoke(app, list(args))


@pytest.fixture
def configure(tmp_path, monkeypatch):  # type: ignore[no-untyped-def]
    """``configure(url)``: the commands use the database at ``url`` and ``tmp/data``; returns the data dir."""

    def use(url: str) -> Path:
        monkeypatch.setenv("PREFLAB_DATABASE_URL", url)
        monkeypatch.setenv("PREFLAB_DATA_DIR", str(tmp_path / "data"))
        monkeypatch.delenv("MINARI_DATASETS_PATH", raising=False)
        get_settings.cache_clear()
        return tmp_path / "data"

    yield use
    get_settings.cache_clear()


def segments() -> list[Segment]:
    """Four real Hopper segments (two consecutive pairs of one rollout episode each, MuJoCo
    state saved), one with a state that is not its own (random), one without rewards or state."""
    real = collect_segments(linear_policy(), "Hopper-v5", 4, seed=5)
    assert [s.meta["episode"] for s in real] == [0, 0, 1, 1]
    fake = Segment.synthetic(np.random.default_rng(1), 40)
    bare = Segment(
        obs=real[0].obs[:30], actions=real[0].actions[:30], true_rewards=np.full(30, np.nan, dtype=np.float32),
        qpos=np.zeros((30, 0)), qvel=np.zeros((30, 0)), env_id="Hopper-v5", meta={"source": "demo"},
    )  # fmt: skip
    return [*real, fake, bare]


def make_experiment(url: str, data: Path, segs: list[Segment], name: str = "hop") -> tuple[int, list[int]]:
    """An experiment with one clip per segment, its .npz where the worker keeps them."""
    with opened(url) as db, db.session() as s:
        exp = Experiment(name=name, env_id="Hopper-v5", description="hop", config={"gold_rate": 0.0})
        s.add(exp)
        s.flush()
        ids = []
        for i, seg in enumerate(segs):
            path = segments_dir(experiment_dir(data, exp.id), 0) / f"seg_{i:03d}.npz"
            seg.save(path)
            clip = Clip(experiment_id=exp.id, key=f"c{i}", video_path=f"clips/{exp.id}/c{i}.mp4",
                        segment_path=str(path.relative_to(data.resolve())), n_steps=seg.n_steps, fps=30.0,
                        true_return=seg.true_return)  # fmt: skip
            s.add(clip)
            s.flush()
            ids.append(clip.id)
        return exp.id, ids


def label_everything(url: str, exp_id: int, clips: list[int]) -> dict[str, int]:
    """Three ordinary pairs for two labellers each and a gold pair (clip 0 better); ann answers
    the gold pair right, bob wrong, so their labels weigh differently. Returns the pairs' ids."""
    with opened(url) as db, db.session() as s:
        pairs = {
            name: Comparison(experiment_id=exp_id, clip_a_id=clips[a], clip_b_id=clips[b], labels_wanted=2)
            for name, (a, b) in {"p0": (0, 1), "p1": (2, 3), "p2": (4, 5), "gold": (0, 2)}.items()
        }
        s.add_all(pairs.values())
        s.flush()
        mark_gold(s, pairs["gold"], clips[0])
        ids = {name: c.id for name, c in pairs.items()}
    plan = {
        "ann": {"gold": "right answer", "p0": "left", "p1": "equal", "p2": "skip"},
        "bob": {"gold": "wrong answer", "p0": "right", "p1": "cant_tell", "p2": "left"},
    }
    for who, answers in plan.items():
        lid, _ = add_labeller(url, who)
        name_of = {cid: name for name, cid in ids.items()}
        for n in range(len(answers)):
            with opened(url) as db, db.session() as s:
                exp = s.get(Experiment, exp_id)
                (lease,) = next_assignments(s, lid, exp, 1, lease_seconds=600, gold_rate=1.0 if n == 0 else 0.0)
                choice = answers[name_of[lease.comparison_id]]
                if choice.endswith("answer"):
                    better_left = lease.left_clip_id == clips[0]
                    choice = "left" if better_left == (choice == "right answer") else "right"
                submit_label(s, lid, lease.id, choice, 900)
    return ids


def load(root: Path, monkeypatch: pytest.MonkeyPatch, dataset_id: str = DATASET):  # type: ignore[no-untyped-def]
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    return minari.load_dataset(dataset_id)


def preferences(dataset) -> list[dict]:  # type: ignore[no-untyped-def]
    text = (Path(dataset.storage.data_path) / "preferences.jsonl").read_text()
    return [json.loads(line) for line in text.splitlines()]


def test_minari_loads_the_segments_and_labels_as_they_were(migrated_url, configure, tmp_path, monkeypatch):
    data_dir = configure(migrated_url)
    segs = segments()
    exp_id, clips = make_experiment(migrated_url, data_dir, segs)
    pairs = label_everything(migrated_url, exp_id, clips)
    root = tmp_path / "datasets"
    monkeypatch.setattr("trainer.minari_export.CHUNK", 4)  # handed to Minari in two pieces

    r = preflab("export", "--format", "minari", "--experiment", "hop", "--out", str(root))
    assert r.exit_code == 0, r.output
    assert f"wrote Minari dataset {DATASET}" in r.output and "6 episodes" in r.output and "8 labels" in r.output
    ds = load(root, monkeypatch)
    assert ds.id == DATASET and ds.spec.env_spec.id == "Hopper-v5" and len(ds) == 6
    assert ds.total_steps == sum(s.n_steps for s in segs)
    assert ds.observation_space.shape == (11,) and ds.action_space.shape == (3,)
    meta = list(ds.storage.get_episode_metadata(range(6)))
    assert [int(m["clip_id"]) for m in meta] == clips  # episode i is the i-th clip by id

    for i, (seg, ep) in enumerate(zip(segs, ds.iterate_episodes())):
        n = seg.n_steps
        assert ep.id == i and len(ep) == n and ep.observations.shape == (n + 1, 11)
        np.testing.assert_array_equal(ep.observations[:n], seg.obs)
        np.testing.assert_array_equal(ep.actions, seg.actions)
        assert not ep.terminations.any() and ep.truncations.tolist() == [False] * (n - 1) + [True]
        assert (ep.infos["clip_id"] == clips[i]).all() and len(ep.infos["rollout_step"]) == n + 1
    eps = list(ds.iterate_episodes())
    # Real segments: the true rewards, and the final observation replayed from the saved
    # state; where the next segment of the same rollout follows, it begins with that observation.
    for i in range(4):
        np.testing.assert_array_equal(eps[i].rewards, segs[i].true_rewards)
        assert meta[i]["final_observation"] == "replayed" and bool(meta[i]["rewards_known"])
        assert not np.array_equal(eps[i].observations[-1], segs[i].obs[-1])
    for first, second in ((0, 1), (2, 3)):
        assert segs[second].meta["start_step"] == segs[first].meta["start_step"] + segs[first].n_steps
        np.testing.assert_allclose(eps[first].observations[-1], segs[second].obs[0], atol=1e-5)
    # A state that does not replay to the recorded observations, or none at all: repeated.
    for i in (4, 5):
        assert meta[i]["final_observation"] == "repeated"
        np.testing.assert_array_equal(eps[i].observations[-1], segs[i].obs[-1])
    np.testing.assert_array_equal(eps[4].rewards, segs[4].true_rewards)
    assert not bool(meta[5]["rewards_known"]) and (eps[5].rewards == 0).all()
    assert "fell_at" in meta[0] or "fell_at" in meta[1]  # the scripted hopper falls

    # The preference table: the labels as the JSON export has them, against episodes.
    prefs = preferences(ds)
    with opened(migrated_url) as db, db.read_session() as s:
        exported = list(iter_rows(s, ExportFilter(experiment_id=exp_id)))
    assert [p["label_id"] for p in prefs] == [e["label_id"] for e in exported] and len(prefs) == 8
    episode_of = {c: i for i, c in enumerate(clips)}
    for p, e in zip(prefs, exported):
        assert (p["left_clip_id"], p["right_clip_id"], p["choice"]) == (
            e["left_clip_id"],
            e["right_clip_id"],
            e["choice"],
        )
        assert (p["left_episode_id"], p["right_episode_id"]) == (
            episode_of[e["left_clip_id"]],
            episode_of[e["right_clip_id"]],
        )
        assert (p["weight"], p["labeller_flagged"], p["labeller_id"]) == (
            e["weight"],
            e["labeller_flagged"],
            e["labeller_id"],
        )
        assert p["target"] == {"left": 1.0, "right": 0.0, "equal": 0.5}.get(p["choice"])
        assert p["is_gold"] == (p["comparison_id"] == pairs["gold"])
    weight = {p["labeller"]: p["weight"] for p in prefs}
    assert weight["ann"] > weight["bob"] > 0  # right and wrong on gold
    assert {p["choice"] for p in prefs} == {"left", "right", "equal", "cant_tell", "skip"}
    assert ds.storage.metadata["preflab_preferences"] == 8 and ds.storage.metadata["preflab_experiment_id"] == exp_id


def test_refusals_say_what_to_do_and_write_nothing(sqlite_url, configure, tmp_path, monkeypatch):
    from app.db import upgrade

    upgrade(sqlite_url)
    data_dir = configure(sqlite_url)
    root = tmp_path / "datasets"
    segs = segments()
    exp_id, clips = make_experiment(sqlite_url, data_dir, segs)

    unknown = preflab("export", "--format", "minari", "--experiment", "nope", "--out", str(root))
    assert unknown.exit_code == 1 and "experiment list" in unknown.output
    unnamed = preflab("export", "--format", "minari", "--out", str(root))
    assert unnamed.exit_code == 1 and "--experiment" in unnamed.output
    empty = preflab("export", "--format", "minari", "-e", "hop", "--out", str(root))
    assert empty.exit_code == 1 and "no labels" in empty.output
    assert preflab("export", "--format", "csv", "--force").exit_code == 1

    label_everything(sqlite_url, exp_id, clips)
    bad_id = preflab("export", "--format", "minari", "-e", "hop", "--out", str(root), "--dataset-id", "hop prefs")
    assert bad_id.exit_code == 1 and "not a Minari dataset id" in bad_id.output
    # Two segment files gone: refused, naming the clips; --skip-missing exports the rest.
    gone = [clips[3], clips[5]]
    for cid in gone:
        (experiment_dir(data_dir, exp_id) / "segments" / "policy_000" / f"seg_{clips.index(cid):03d}.npz").unlink()
    missing = preflab("export", "--format", "minari", "-e", "hop", "--out", str(root))
    assert missing.exit_code == 1, missing.output
    assert (
        f"clip {gone[0]}: " in missing.output
        and f"clip {gone[1]}: " in missing.output
        and "--skip-missing" in missing.output
    )
    assert not (root / DATASET).exists() and not list(root.glob(".preflab-export-*"))
    partial = preflab("export", "--format", "minari", "-e", "hop", "--out", str(root), "--skip-missing")
    assert partial.exit_code == 0, partial.output
    ds = load(root, monkeypatch)
    kept = [c for c in clips if c not in gone and c != clips[4]]  # clip 4 was only paired with clip 5
    assert [int(m["clip_id"]) for m in ds.storage.get_episode_metadata(range(len(ds)))] == kept
    assert {p["comparison_id"] for p in preferences(ds)} and all(
        p["left_clip_id"] in kept and p["right_clip_id"] in kept for p in preferences(ds)
    )
    assert "left out 2 clip(s)" in partial.output
    # The dataset is there: refused without --force, replaced with it.
    again = preflab("export", "--format", "minari", "-e", "hop", "--out", str(root), "--skip-missing")
    assert again.exit_code == 1 and "--force" in again.output
    forced = preflab("export", "--format", "minari", "-e", "hop", "--out", str(root), "--skip-missing", "--force",
                     "--labeller", "ann")  # fmt: skip
    assert forced.exit_code == 0, forced.output
    assert {p["labeller"] for p in preferences(load(root, monkeypatch))} == {"ann"}
    assert not list(root.glob(".preflab-export-*"))
    # Without --out: Minari's own root, where minari.load_dataset looks.
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari-home"))
    home = preflab("export", "--format", "minari", "-e", "hop", "--skip-missing", "--dataset-id", "mine/hop-v3")
    assert home.exit_code == 0, home.output
    assert len(minari.load_dataset("mine/hop-v3")) == len(kept) and not (root / "mine").exists()
    # A directory that is not a Minari dataset is never replaced.
    (root / "preflab" / "hop" / "prefs-v1").mkdir(parents=True)
    other = preflab("export", "--format", "minari", "-e", "hop", "--out", str(root), "--skip-missing", "--force",
                    "--dataset-id", "preflab/hop/prefs-v1")  # fmt: skip
    assert other.exit_code == 1 and "not a Minari dataset" in other.output
    # Without minari installed: how to install it.
    monkeypatch.setitem(sys.modules, "minari", None)
    none = preflab("export", "--format", "minari", "-e", "hop", "--out", str(tmp_path / "elsewhere"))
    assert none.exit_code == 1 and "pip install 'minari>=0.5'" in none.output
    assert not (tmp_path / "elsewhere").exists()
