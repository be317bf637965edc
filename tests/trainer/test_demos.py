"""Demonstrations: demo collection, Minari/imitation import, slicing, CLI. (The experts they
come from: tests/trainer/experts/.)"""

from __future__ import annotations

import json
import re
from pathlib import Path

import gymnasium as gym
import h5py
import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from preflab.cli import app
from trainer.demos import bundled_demos_path, collect_demos, import_imitation, import_minari, slice_demos
from trainer.types import DemoFormatError, Demos

torch.set_num_threads(1)
runner = CliRunner()


def flat(output: str) -> str:
    """CLI output without rich's box drawing and line wrapping, for substring checks."""
    return re.sub(r"[\s│╭╮╰╯─]+", " ", output)


def random_episodes(env_id: str, n: int, max_steps: int, seed: int = 0) -> list[dict[str, np.ndarray]]:
    """Real env rollouts with random actions, Minari-style: T+1 observations per episode."""
    env = gym.make(env_id)
    env.action_space.seed(seed)
    eps = []
    for i in range(n):
        obs, _ = env.reset(seed=seed + i)
        rows: dict[str, list] = {"observations": [obs], "actions": [], "rewards": [], "terminations": [], "truncations": []}
        for t in range(max_steps):
            act = env.action_space.sample()
            obs, rew, term, trunc, _ = env.step(act)
            rows["observations"].append(obs)
            rows["actions"].append(act)
            rows["rewards"].append(rew)
            rows["terminations"].append(term)
            rows["truncations"].append(trunc or (t == max_steps - 1 and not term))
            if term or trunc:
                break
        eps.append({k: np.asarray(v) for k, v in rows.items()})
    env.close()
    return eps


def test_collected_demos_are_raw_observations_and_true_rewards(tmp_path: Path, tiny_expert: Path) -> None:
    demos = collect_demos(tiny_expert, n_episodes=2, seed=5, command="t")
    assert demos.n_episodes == 2 and demos.meta["source"] == "expert" and demos.meta["env_id"] == "Hopper-v5"
    assert demos.meta["seed"] == 5 and "mean" in demos.meta["expert_return"]
    assert demos.meta["expert_return"]["mean"] == pytest.approx(demos.episode_returns().mean(), rel=1e-5)
    # Replaying the recorded actions in a fresh env gives back the same raw observations
    # and rewards: nothing was normalised, nothing was made up.
    env = gym.make("Hopper-v5")
    for i, ep in enumerate(demos.episodes()):
        obs, _ = env.reset(seed=5 + i)
        for t in range(ep.start, ep.stop):
            np.testing.assert_allclose(demos.obs[t], obs, rtol=1e-5, atol=1e-5)
            obs, rew, term, trunc, _ = env.step(demos.actions[t])
            assert demos.rewards[t] == pytest.approx(rew, rel=1e-5, abs=1e-5)
            assert demos.terminals[t] == term
        assert term or trunc  # each episode was recorded to its end
    again = Demos.load(demos.save(tmp_path / "demos.npz"))
    np.testing.assert_array_equal(again.actions, demos.actions)
    assert again.meta["expert_return"] == demos.meta["expert_return"]


def test_noisy_collection_records_the_experts_own_actions_off_its_path(tiny_expert: Path) -> None:
    from trainer.experts import load_expert

    clean = collect_demos(tiny_expert, n_episodes=2, seed=5, command="t")
    noisy = collect_demos(tiny_expert, n_episodes=2, seed=5, command="t", action_noise=0.5)
    assert noisy.meta["action_noise"] == 0.5
    # The env ran other actions: the states drift away from the noiseless episode's.
    n = min(len(clean.obs), len(noisy.obs))
    assert not np.allclose(clean.obs[:n], noisy.obs[:n], atol=1e-3)
    # ... but each recorded action is the expert's own at the state it was in.
    model, vecnorm = load_expert(tiny_expert)
    want, _ = model.predict(vecnorm.normalize_obs(noisy.obs).astype(np.float32), deterministic=True)
    np.testing.assert_allclose(noisy.actions, np.clip(want, -1, 1), atol=1e-5)
    # And the same seed gives the same noise: collecting again is reproducible.
    again = collect_demos(tiny_expert, n_episodes=2, seed=5, command="t", action_noise=0.5)
    np.testing.assert_array_equal(again.obs, noisy.obs)


def test_whole_episodes_leave_out_the_falls_and_say_when_there_are_too_few() -> None:
    from trainer.experts import bundled_expert_dir

    expert = bundled_expert_dir("Hopper-v5")
    demos = collect_demos(expert, n_episodes=2, seed=0, command="t", action_noise=0.05, whole_episodes=True)
    assert demos.n_episodes == 2 and not demos.terminals.any()
    assert [ep.stop - ep.start for ep in demos.episodes()] == [1000, 1000]
    seeds = demos.meta["episode_seeds"]
    assert demos.meta["episodes_fell_and_dropped"] == seeds[-1] + 1 - 2  # every seed tried was kept or fell
    assert demos.meta["episodes_fell_and_dropped"] >= 1  # at 5 % noise the bundled expert falls now and then
    with pytest.raises(ValueError, match="reached the time limit"):
        collect_demos(expert, n_episodes=2, seed=0, command="t", action_noise=1.5, whole_episodes=True, max_tries=3)
    with pytest.raises(ValueError, match="action_noise"):
        collect_demos(expert, n_episodes=1, command="t", action_noise=-0.1)


# ----------------------------------------------------------------------------- Minari


def write_minari_h5(root: Path, episodes: list[dict[str, np.ndarray]], env_id: str | None, legacy: bool = False) -> Path:
    """Minari's hdf5 storage layout: <root>/data/{metadata.json, main_data.hdf5}."""
    data = root / "data"
    data.mkdir(parents=True)
    meta = {"total_episodes": len(episodes), "total_steps": sum(len(e["actions"]) for e in episodes),
            "data_format": "hdf5", "dataset_id": "test/hopper/random-v0"}  # fmt: skip
    if env_id:
        meta["env_spec"] = json.dumps({"id": env_id, "max_episode_steps": 1000})
    with h5py.File(data / "main_data.hdf5", "w") as f:
        if legacy:  # Minari < 0.4 kept the metadata as file attributes
            f.attrs.update({k: v for k, v in meta.items()})
        for i, ep in enumerate(episodes):
            g = f.create_group(f"episode_{i}")
            g.attrs["id"] = i
            for key, value in ep.items():
                g.create_dataset(key, data=value)
    if not legacy:
        (data / "metadata.json").write_text(json.dumps(meta))
    return root


def test_import_minari_reads_episodes_and_drops_the_final_observation(tmp_path: Path) -> None:
    eps = random_episodes("Hopper-v5", 3, 40)
    demos = import_minari(write_minari_h5(tmp_path / "ds", eps, "Hopper-v5"))
    lengths = [len(e["actions"]) for e in eps]
    assert demos.n_episodes == 3 and list(demos.episode_ends) == list(np.cumsum(lengths))
    assert demos.meta["env_id"] == "Hopper-v5" and demos.meta["source"] == "minari"
    np.testing.assert_allclose(demos.obs[: lengths[0]], eps[0]["observations"][:-1], rtol=1e-6)
    np.testing.assert_allclose(demos.episode_returns(), [e["rewards"].sum() for e in eps], rtol=1e-5)
    assert demos.terminals.sum() == sum(int(e["terminations"].any()) for e in eps)

    legacy = import_minari(write_minari_h5(tmp_path / "old", eps, "Hopper-v5", legacy=True) / "data" / "main_data.hdf5")
    np.testing.assert_array_equal(legacy.actions, demos.actions)
    assert legacy.meta["env_id"] == "Hopper-v5"


def test_import_minari_reads_a_dataset_written_by_minari_itself(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    minari = pytest.importorskip("minari")
    from minari.data_collector import EpisodeBuffer

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    eps = random_episodes("Hopper-v5", 2, 30, seed=7)
    buffers = [EpisodeBuffer(seed=7 + i, **ep) for i, ep in enumerate(eps)]
    env = gym.make("Hopper-v5")
    ds = minari.create_dataset_from_buffers(
        "preflab/hopper/random-v0", buffers, env=env, algorithm_name="random", author="preflab",
        author_email="preflab@example.org", code_permalink="https://example.org", description="test", eval_env=env,
    )  # fmt: skip
    demos = import_minari(tmp_path / "preflab" / "hopper" / "random-v0")
    assert demos.meta["env_id"] == "Hopper-v5" and demos.meta["dataset_id"] == "preflab/hopper/random-v0"
    assert len(demos.obs) == ds.total_steps and demos.n_episodes == ds.total_episodes == 2
    np.testing.assert_allclose(demos.actions[: len(eps[0]["actions"])], eps[0]["actions"], rtol=1e-6)


def test_import_minari_names_what_is_wrong(tmp_path: Path) -> None:
    eps = random_episodes("Hopper-v5", 2, 20)
    with pytest.raises(DemoFormatError, match="does not exist"):
        import_minari(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DemoFormatError, match="no main_data.hdf5"):
        import_minari(tmp_path / "empty")
    bad = [dict(e) for e in eps]
    del bad[1]["rewards"]
    with pytest.raises(DemoFormatError, match=r"episode_1 lacks \['rewards'\]"):
        import_minari(write_minari_h5(tmp_path / "missing", bad, "Hopper-v5"))
    short = [dict(e) for e in eps]
    short[0]["observations"] = short[0]["observations"][:-3]
    with pytest.raises(DemoFormatError, match="'observations' has .* rows"):
        import_minari(write_minari_h5(tmp_path / "short", short, "Hopper-v5"))
    with pytest.raises(DemoFormatError, match="observations have 11 dims but Humanoid-v5 observations have 348"):
        import_minari(write_minari_h5(tmp_path / "wrongenv", eps, "Hopper-v5"), env_id="Humanoid-v5")
    (tmp_path / "garbage" / "data").mkdir(parents=True)
    (tmp_path / "garbage" / "data" / "main_data.hdf5").write_bytes(b"not hdf5 at all")
    with pytest.raises(DemoFormatError, match="not a readable HDF5"):
        import_minari(tmp_path / "garbage")


# ----------------------------------------------------------------------------- imitation


def write_imitation_npz(path: Path, eps: list[dict[str, np.ndarray]], with_rews: bool = True) -> Path:
    """imitation's old ``types.save`` layout: flat arrays + split ``indices``."""
    lengths = [len(e["actions"]) for e in eps]
    arrays = {
        "obs": np.concatenate([e["observations"] for e in eps]),
        "acts": np.concatenate([e["actions"] for e in eps]),
        "terminal": np.array([bool(e["terminations"][-1]) for e in eps]),
        "indices": np.cumsum(lengths)[:-1],
    }
    if with_rews:
        arrays["rews"] = np.concatenate([e["rewards"] for e in eps])
    np.savez_compressed(path, **arrays)
    return path


def test_import_imitation_npz(tmp_path: Path) -> None:
    eps = random_episodes("Hopper-v5", 3, 30, seed=2)
    demos = import_imitation(write_imitation_npz(tmp_path / "t.npz", eps), env_id="Hopper-v5")
    lengths = [len(e["actions"]) for e in eps]
    assert demos.n_episodes == 3 and len(demos.obs) == sum(lengths)
    assert demos.meta == demos.meta | {"env_id": "Hopper-v5", "source": "imitation"}
    start = lengths[0]
    np.testing.assert_allclose(demos.obs[start : start + lengths[1]], eps[1]["observations"][:-1], rtol=1e-6)
    np.testing.assert_allclose(demos.episode_returns(), [e["rewards"].sum() for e in eps], rtol=1e-5)
    ends = demos.episode_ends - 1
    assert list(demos.terminals[ends]) == [bool(e["terminations"][-1]) for e in eps]
    assert demos.terminals.sum() == demos.terminals[ends].sum()  # only at episode ends

    no_rews = import_imitation(write_imitation_npz(tmp_path / "n.npz", eps, with_rews=False))
    assert np.isnan(no_rews.rewards).all() and no_rews.meta["expert_return"] is None


def test_import_imitation_names_what_is_wrong(tmp_path: Path) -> None:
    eps = random_episodes("Hopper-v5", 2, 20)
    with pytest.raises(DemoFormatError, match="do not exist"):
        import_imitation(tmp_path / "nope.npz")
    np.savez(tmp_path / "k.npz", obs=np.zeros((3, 11)), acts=np.zeros((2, 3)))
    with pytest.raises(DemoFormatError, match=r"lacks \['terminal', 'indices'\]"):
        import_imitation(tmp_path / "k.npz")
    path = write_imitation_npz(tmp_path / "o.npz", eps)
    data = dict(np.load(path))
    data["obs"] = data["obs"][:-1]
    np.savez(tmp_path / "o2.npz", **data)
    with pytest.raises(DemoFormatError, match="one final observation per trajectory"):
        import_imitation(tmp_path / "o2.npz")
    with pytest.raises(DemoFormatError, match="observations have 11 dims but Walker2d-v5 observations have 17"):
        import_imitation(path, env_id="Walker2d-v5")
    import pickle

    (tmp_path / "p.pkl").write_bytes(pickle.dumps([1, 2, 3]))
    with pytest.raises(DemoFormatError, match="pickle"):
        import_imitation(tmp_path / "p.pkl")
    (tmp_path / "dir").mkdir()
    with pytest.raises(DemoFormatError, match="not a saved HuggingFace dataset"):
        import_imitation(tmp_path / "dir")


# ----------------------------------------------------------------------------- slicing


def test_slice_demos_cuts_windows_inside_episodes() -> None:
    rng = np.random.default_rng(0)
    lengths = [100, 50, 200]
    n = sum(lengths)
    # obs[:, 0] = global step index, obs[:, 1] = episode id: lets us check where windows came from.
    ep_id = np.repeat(np.arange(3), lengths)
    obs = np.stack([np.arange(n), ep_id, rng.normal(size=n)], 1).astype(np.float32)
    terminals = np.zeros(n, bool)
    terminals[99] = True
    src = Demos(obs, rng.normal(size=(n, 2)).astype(np.float32), np.ones(n, np.float32), terminals,
                np.cumsum(lengths), {"env_id": "X", "source": "expert"})  # fmt: skip
    out = slice_demos(src, n_segments=8, segment_len=60, seed=1)
    assert out.n_episodes == 8 and len(out.obs) == 480
    assert list(out.episode_ends) == list(range(60, 481, 60))
    for s in out.episodes():
        steps, eps = out.obs[s, 0], out.obs[s, 1]
        assert np.all(np.diff(steps) == 1), "a window must be contiguous"
        assert len(set(eps)) == 1 and eps[0] != 1, "windows never cross episodes; the 50-step one is too short"
    assert out.meta["env_id"] == "X" and out.meta["sliced"]["segment_len"] == 60
    assert out.terminals.sum() == sum(1 for s in out.episodes() if out.obs[s.stop - 1, 0] == 99)
    again = slice_demos(src, 8, 60, seed=1)
    np.testing.assert_array_equal(again.obs, out.obs)
    assert not np.array_equal(slice_demos(src, 8, 60, seed=2).obs, out.obs)
    with pytest.raises(ValueError, match="longest episode has 200 steps"):
        slice_demos(src, 1, 201)


# ----------------------------------------------------------------------------- CLI


def test_cli_demos_collect_info_and_import(tmp_path: Path, tiny_expert: Path) -> None:
    out = tmp_path / "d.npz"
    res = runner.invoke(app, ["demos", "collect", "--expert", str(tiny_expert), "--episodes", "2", "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert "episodes:         2" in res.output and out.is_file()
    res = runner.invoke(app, ["demos", "info", str(out)])
    assert res.exit_code == 0 and "Hopper-v5" in res.output and "expert_return" in res.output

    eps = random_episodes("Hopper-v5", 2, 20)
    src = write_imitation_npz(tmp_path / "im.npz", eps)
    res = runner.invoke(app, ["demos", "import", "--format", "imitation", str(src), "--out", str(tmp_path / "i.npz"), "--env", "Hopper-v5"])
    assert res.exit_code == 0, res.output
    assert Demos.load(tmp_path / "i.npz").meta["command"].startswith("preflab")


def test_cli_reports_bad_input_with_exit_code_2(tmp_path: Path) -> None:
    res = runner.invoke(app, ["demos", "info", str(tmp_path / "missing.npz")])
    assert res.exit_code == 2 and "does not exist" in flat(res.output)
    res = runner.invoke(app, ["demos", "import", "--format", "minari", str(tmp_path), "--out", str(tmp_path / "o.npz")])
    assert res.exit_code == 2 and "main_data.hdf5" in flat(res.output)
    res = runner.invoke(app, ["demos", "collect", "--expert", str(tmp_path), "--out", str(tmp_path / "o.npz")])
    assert res.exit_code == 2 and "not an expert directory" in flat(res.output)
    res = runner.invoke(app, ["demos", "collect", "--expert", str(tmp_path), "--out", str(tmp_path / "o.txt")])
    assert res.exit_code == 2 and ".npz" in flat(res.output)



def _bundled_copy() -> dict[str, np.ndarray]:
    data = np.load(bundled_demos_path("Hopper-v5"))
    return {k: data[k].copy() for k in data.files}


def test_broken_demo_files_are_refused_before_anything_trains_with_the_step_or_limit_named(tmp_path: Path) -> None:
    arrays = _bundled_copy()
    arrays["obs"][1500, 4] = np.nan  # episode 1 of the bundled demos (1,000 steps each)
    np.savez_compressed(tmp_path / "nan.npz", **arrays)
    out = tmp_path / "run"
    res = runner.invoke(app, ["run", "--demos", str(tmp_path / "nan.npz"), "--steps", "2048", "--out", str(out)])
    assert res.exit_code == 2, res.output
    assert "'obs' holds NaN or infinite values at 1 step(s) (first: step 1500, in episode 1)" in flat(res.output)
    assert not out.exists()  # nothing started

    arrays = _bundled_copy()
    arrays["actions"][3, 0] = np.inf
    np.savez_compressed(tmp_path / "inf.npz", **arrays)
    with pytest.raises(DemoFormatError, match=r"'actions' holds NaN or infinite values .* step 3, in episode 0"):
        Demos.load(tmp_path / "inf.npz")

    # Another env's demos: refused by `preflab run --env` before it trains.
    res = runner.invoke(app, ["run", "--env", "Humanoid-v5", "--demos", str(bundled_demos_path("Hopper-v5")), "--out", str(out)])
    assert res.exit_code == 2 and "observations have 11 dims but Humanoid-v5 observations have 348" in flat(res.output)


def test_a_demo_file_that_unpacks_past_the_limit_is_refused_without_reading_it(tmp_path: Path, monkeypatch) -> None:
    # 171 MB of zeros compresses to under 1 MB: a small file, a large allocation.
    n = 3_000_000
    zeros = np.zeros((n, 10), np.float32)
    np.savez_compressed(tmp_path / "bomb.npz", obs=zeros, actions=zeros[:, :3], rewards=zeros[:, 0],
                        terminals=np.zeros(n, bool), episode_ends=np.array([n]))
    del zeros
    assert (tmp_path / "bomb.npz").stat().st_size < 1_000_000
    monkeypatch.setenv("PREFLAB_MAX_DEMO_BYTES", str(50 * 2**20))
    with pytest.raises(DemoFormatError, match=r"unpacks to 163 MiB, more than the 50 MiB limit; .* PREFLAB_MAX_DEMO_BYTES"):
        Demos.load(tmp_path / "bomb.npz")

    # A header that claims more than the member holds (a crafted file) is corrupt, not allocated.
    import zipfile

    with zipfile.ZipFile(tmp_path / "liar.npz", "w") as z:
        header = {"descr": "<f4", "fortran_order": False, "shape": (10**12, 11)}
        with z.open("obs.npy", "w") as f:
            np.lib.format.write_array_header_1_0(f, header)
            f.write(b"\0" * 64)
    with pytest.raises(DemoFormatError, match=r"'obs' declares shape \(1000000000000, 11\) .* the file is corrupt"):
        Demos.load(tmp_path / "liar.npz")
