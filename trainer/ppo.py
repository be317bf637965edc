"""PPO fine-tuning of the BC policy on the learned reward.

Three pieces:

- ``LearnedRewardVecEnv``: a VecEnv wrapper that hands PPO the normalised learned reward
  and keeps the env's true reward in ``info["true_reward"]`` (and finished episodes'
  true returns in ``info["true_episode_return"]`` and ``true_episode_returns``).
- ``BCRegularizedPPO``: SB3 PPO with (1) a value warm-up — for the first
  ``value_warmup_timesteps`` of every ``learn`` call only the value head is trained and
  the actor is left exactly as it is, so the first policy-gradient steps use sensible
  advantages instead of wrecking the cloned behaviour with an untrained critic; and
  (2) an optional BC term: after each PPO update a few Adam steps on the BC loss of the
  demos, with a step size ``bc_coef × lr`` that decays linearly to 0 over
  ``bc_decay_timesteps`` (Adam is invariant to a constant loss scale, so the weight of
  the BC term is expressed as its step size).
- ``finetune``: load a policy directory (from ``trainer.bc``) or continue a bundle,
  and run PPO on a reward model.

A policy directory holds ``policy.zip`` (SB3 PPO) and ``vecnormalize.pkl`` (the
observation normaliser the actor was trained behind); see ``PolicyBundle``.
"""

from __future__ import annotations

import io
import json
import pickle
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3 import PPO
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.running_mean_std import RunningMeanStd
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecEnvWrapper, VecNormalize
from stable_baselines3.common.vec_env.base_vec_env import VecEnvObs, VecEnvStepReturn

from trainer.envs import TRAINING_HORIZON, training_env
from trainer.files import atomic_write_bytes

RewardFn = Callable[[np.ndarray, np.ndarray], np.ndarray]


@dataclass
class PPOConfig:
    """PPO settings for fine-tuning (documented in docs/trainer.md)."""

    n_envs: int = 8
    """Envs stepped together: one policy/reward forward pass serves all of them."""
    n_steps: int = 256
    """Steps per env per rollout: n_envs × n_steps = 2048 transitions per update."""
    batch_size: int = 64
    """SB3's default: 4× the gradient steps of 256 per sample, which a 100 k-step pilot
    needed (937 vs 321 true return)."""
    n_epochs: int = 10
    learning_rate: float = 3e-4
    """SB3's default; the product presets use 1e-4 (docs/decisions/0003-ppo-lr-1e-4.md)."""
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_range: float = 0.2
    ent_coef: float = 0.0
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    target_kl: float | None = None
    pi_layers: tuple[int, ...] = (256, 256, 256)
    vf_layers: tuple[int, ...] = (256, 256, 256)
    log_std_init: float = 0.0
    """SB3's default, for a policy that starts random; BC overwrites it (``BCConfig.log_std``)."""
    horizon: int = TRAINING_HORIZON
    fallen_reward: float | None = None
    """The reward PPO sees on every step after the env would have terminated (the training
    env runs on: ``trainer.envs.IgnoreTermination``), in the learned reward's normalised
    units; None: the learned reward of those steps as it is. The true reward already pays
    0 there; a reward model, being a function of one step, cannot know the episode ended
    and keeps paying a hopper that tipped over the limits and recovered. Has no effect on
    the true-reward baseline."""

    def policy_kwargs(self) -> dict[str, Any]:
        return {
            "net_arch": {"pi": list(self.pi_layers), "vf": list(self.vf_layers)},
            "log_std_init": self.log_std_init,
            "activation_fn": torch.nn.Tanh,
        }

    def ppo_kwargs(self) -> dict[str, Any]:
        return {
            "n_steps": self.n_steps,
            "batch_size": self.batch_size,
            "n_epochs": self.n_epochs,
            "learning_rate": self.learning_rate,
            "gamma": self.gamma,
            "gae_lambda": self.gae_lambda,
            "clip_range": self.clip_range,
            "ent_coef": self.ent_coef,
            "vf_coef": self.vf_coef,
            "max_grad_norm": self.max_grad_norm,
            "target_kl": self.target_kl,
        }


class LearnedRewardVecEnv(VecEnvWrapper):
    """Replaces the env reward with ``reward_fn(obs_before_step, action)``.

    The true reward goes to ``info["true_reward"]``; when an episode ends its true return
    is put in ``info["true_episode_return"]`` and appended to ``true_episode_returns``.
    With ``reward_fn=None`` the true reward is passed through (the true-reward baseline)
    and still recorded the same way.
    """

    def __init__(
        self, venv: VecEnv, reward_fn: RewardFn | None, history: int = 100, fallen_reward: float | None = None
    ) -> None:
        super().__init__(venv)
        self.reward_fn = reward_fn
        self.fallen_reward = fallen_reward
        self.true_episode_returns: deque[float] = deque(maxlen=history)
        self._true_running = np.zeros(self.num_envs)
        self._last_obs: np.ndarray | None = None
        self._actions: np.ndarray | None = None

    def set_reward_fn(self, reward_fn: RewardFn | None) -> None:
        """Swap in a refitted reward model's scorer (between PPO rounds)."""
        self.reward_fn = reward_fn

    def reset(self) -> VecEnvObs:
        obs = self.venv.reset()
        self._last_obs = np.asarray(obs).copy()
        self._true_running[:] = 0.0
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions).copy()
        self.venv.step_async(actions)

    def step_wait(self) -> VecEnvStepReturn:
        obs, true_rewards, dones, infos = self.venv.step_wait()
        if self._last_obs is None or self._actions is None:
            raise RuntimeError("LearnedRewardVecEnv.step_wait called before reset/step_async")
        if self.reward_fn is None:
            rewards = np.asarray(true_rewards, dtype=np.float32)
        else:
            actions = self._actions
            if isinstance(self.action_space, spaces.Box):
                actions = np.clip(actions, self.action_space.low, self.action_space.high)
            rewards = np.asarray(self.reward_fn(self._last_obs, actions), dtype=np.float32).reshape(self.num_envs)
            if self.fallen_reward is not None:
                ended = np.array([bool(info.get("env_terminated")) for info in infos])
                rewards[ended] = self.fallen_reward
        self._true_running += true_rewards
        for i, info in enumerate(infos):
            info["true_reward"] = float(true_rewards[i])
            if dones[i]:
                info["true_episode_return"] = float(self._true_running[i])
                self.true_episode_returns.append(float(self._true_running[i]))
                self._true_running[i] = 0.0
        self._last_obs = np.asarray(obs).copy()
        return obs, rewards, dones, infos


def actor_parameters(policy: Any) -> list[torch.nn.Parameter]:
    """The parameters that decide the actions: policy MLP, action head, log_std."""
    params = list(policy.mlp_extractor.policy_net.parameters()) + list(policy.action_net.parameters())
    if isinstance(getattr(policy, "log_std", None), torch.nn.Parameter):
        params.append(policy.log_std)
    return params


def value_parameters(policy: Any) -> list[torch.nn.Parameter]:
    return list(policy.mlp_extractor.value_net.parameters()) + list(policy.value_net.parameters())


def mean_actions(policy: Any, obs: torch.Tensor) -> torch.Tensor:
    """The Gaussian mean the actor outputs for (already normalised) observations."""
    features = policy.extract_features(obs, policy.pi_features_extractor)
    latent = policy.mlp_extractor.forward_actor(features)
    return policy.action_net(latent)


class BCRegularizedPPO(PPO):
    """PPO with a value-head warm-up per ``learn`` call and an optional decaying BC term."""

    value_warmup_timesteps: int = 0
    bc_coef: float = 0.0
    bc_decay_timesteps: int = 1
    bc_floor: float = 0.0
    bc_steps: int = 10
    bc_batch_size: int = 1024

    def configure(
        self,
        *,
        value_warmup_timesteps: int = 0,
        bc_obs: np.ndarray | None = None,
        bc_actions: np.ndarray | None = None,
        bc_coef: float = 0.0,
        bc_decay_timesteps: int = 200_000,
        bc_floor: float = 0.0,
        bc_steps: int = 10,
        bc_batch_size: int = 1024,
        bc_seed: int = 0,
    ) -> BCRegularizedPPO:
        """Set the warm-up and the BC term. ``bc_obs`` must already be normalised.

        The BC weight falls linearly from ``bc_coef`` to ``bc_floor × bc_coef`` over
        ``bc_decay_timesteps`` and stays there."""
        if not 0.0 <= bc_floor <= 1.0:
            raise ValueError(f"bc_floor must be between 0 and 1, not {bc_floor}")
        self.value_warmup_timesteps = int(value_warmup_timesteps)
        self.bc_coef = float(bc_coef)
        self.bc_decay_timesteps = max(1, int(bc_decay_timesteps))
        self.bc_floor = float(bc_floor)
        self.bc_steps = int(bc_steps)
        self.bc_batch_size = int(bc_batch_size)
        self._bc_obs = None if bc_obs is None else torch.as_tensor(bc_obs, dtype=torch.float32)
        self._bc_actions = None if bc_actions is None else torch.as_tensor(bc_actions, dtype=torch.float32)
        self._bc_rng = np.random.default_rng(bc_seed)
        self._value_optimizer: torch.optim.Optimizer | None = None
        self._bc_optimizer: torch.optim.Optimizer | None = None
        return self

    def _excluded_save_params(self) -> list[str]:
        return super()._excluded_save_params() + [
            "_bc_obs",
            "_bc_actions",
            "_bc_rng",
            "_value_optimizer",
            "_bc_optimizer",
        ]

    def _setup_learn(self, total_timesteps: int, *args: Any, **kwargs: Any) -> Any:
        result = super()._setup_learn(total_timesteps, *args, **kwargs)
        self._learn_start_timesteps = self.num_timesteps
        return result

    def in_value_warmup(self) -> bool:
        start = getattr(self, "_learn_start_timesteps", 0)
        return self.num_timesteps - start <= self.value_warmup_timesteps

    def bc_weight(self) -> float:
        if self.bc_coef <= 0 or getattr(self, "_bc_obs", None) is None:
            return 0.0
        return self.bc_coef * max(self.bc_floor, 1.0 - self.num_timesteps / self.bc_decay_timesteps)

    def train(self) -> None:
        if self.in_value_warmup():
            self._train_value_head()  # the actor stays exactly as BC left it
        else:
            super().train()
            self._bc_regularise()

    def _current_lr(self) -> float:
        return float(self.lr_schedule(self._current_progress_remaining))

    def _train_value_head(self) -> None:
        """Fit the critic to this rollout's returns; the actor is not touched."""
        self.policy.set_training_mode(True)
        params = value_parameters(self.policy)
        if getattr(self, "_value_optimizer", None) is None:
            self._value_optimizer = torch.optim.Adam(params, lr=self._current_lr())
        opt = self._value_optimizer
        assert opt is not None
        losses = []
        for _ in range(self.n_epochs):
            for data in self.rollout_buffer.get(self.batch_size):
                values = self.policy.predict_values(data.observations).flatten()
                loss = torch.nn.functional.mse_loss(data.returns, values)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(params, self.max_grad_norm)
                opt.step()
                losses.append(loss.item())
        self.policy.optimizer.zero_grad(set_to_none=True)
        self._n_updates += self.n_epochs
        self.logger.record("train/value_warmup_loss", float(np.mean(losses)))
        self.logger.record("train/n_updates", self._n_updates)

    def _bc_regularise(self) -> None:
        weight = self.bc_weight()
        if weight <= 0 or self.bc_steps <= 0:
            return
        assert self._bc_obs is not None and self._bc_actions is not None
        params = actor_parameters(self.policy)
        params = [p for p in params if p is not getattr(self.policy, "log_std", None)]
        if self._bc_optimizer is None:
            self._bc_optimizer = torch.optim.Adam(params, lr=self._current_lr())
        for group in self._bc_optimizer.param_groups:
            group["lr"] = weight * self._current_lr()
        n = len(self._bc_obs)
        losses = []
        for _ in range(self.bc_steps):
            idx = torch.as_tensor(self._bc_rng.integers(0, n, size=min(n, self.bc_batch_size)))
            loss = torch.nn.functional.mse_loss(mean_actions(self.policy, self._bc_obs[idx]), self._bc_actions[idx])
            self._bc_optimizer.zero_grad(set_to_none=True)
            loss.backward()
            self._bc_optimizer.step()
            losses.append(loss.item())
        self.policy.optimizer.zero_grad(set_to_none=True)
        if getattr(self, "_logger", None) is not None:  # None outside learn()
            self.logger.record("train/bc_weight", weight)
            self.logger.record("train/bc_loss", float(np.mean(losses)))


# --------------------------------------------------------------------------- bundles


@dataclass
class PolicyBundle:
    """A PPO model and the VecNormalize (obs statistics) its actor sees observations through.

    ``vecnorm.venv`` is the ``LearnedRewardVecEnv`` PPO trains in.
    """

    model: BCRegularizedPPO
    vecnorm: VecNormalize
    config: PPOConfig = field(default_factory=PPOConfig)

    @property
    def reward_env(self) -> LearnedRewardVecEnv:
        env = self.vecnorm.venv
        assert isinstance(env, LearnedRewardVecEnv)
        return env

    def save(self, directory: str | Path) -> Path:
        """Write ``policy.zip``, ``vecnormalize.pkl`` and ``ppo_config.json``.

        Each file is serialised in memory and appears whole (temporary name, then rename),
        so a full disk mid-save raises ``OSError(ENOSPC)`` and leaves any earlier files of
        this directory as they were. (torch writing to a path on a full disk fails with an
        obscure "unexpected pos" RuntimeError instead.) For the three files to change
        together, save into a fresh directory and rename it (trainer/worker/paths.py's
        ``atomic_dir``) or commit with a state file afterwards (trainer/run.py).
        """
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        policy = io.BytesIO()
        self.model.save(policy)
        atomic_write_bytes(directory / "policy.zip", policy.getvalue())
        atomic_write_bytes(directory / "vecnormalize.pkl", pickle.dumps(self.vecnorm))
        atomic_write_bytes(directory / "ppo_config.json", json.dumps(asdict(self.config), indent=2).encode())
        return directory

    def close(self) -> None:
        self.vecnorm.close()


class _DropStepInfo(gym.Wrapper):
    """Empties the per-step info dict but for ``env_terminated``: SB3 deep-copies every info
    on every step, and the MuJoCo envs' reward-term entries cost ~10 % of PPO's CPU time
    that way."""

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, terminated, truncated, ({"env_terminated": True} if info.get("env_terminated") else {})


def make_vec_env(
    env_id: str,
    *,
    n_envs: int,
    seed: int,
    reward_fn: RewardFn | None = None,
    horizon: int = TRAINING_HORIZON,
    fallen_reward: float | None = None,
) -> LearnedRewardVecEnv:
    """``n_envs`` fixed-horizon training envs (Monitor records true episodes) + reward wrapper."""

    def factory(rank: int) -> Callable[[], Any]:
        return lambda: Monitor(_DropStepInfo(training_env(env_id, horizon=horizon)))

    venv = DummyVecEnv([factory(i) for i in range(n_envs)])
    venv.seed(seed)
    return LearnedRewardVecEnv(venv, reward_fn, fallen_reward=fallen_reward)


def _config_vec_env(env_id: str, config: PPOConfig, *, seed: int, reward_fn: RewardFn | None) -> LearnedRewardVecEnv:
    return make_vec_env(
        env_id,
        n_envs=config.n_envs,
        seed=seed,
        reward_fn=reward_fn,
        horizon=config.horizon,
        fallen_reward=config.fallen_reward,
    )


def new_bundle(
    env_id: str,
    *,
    seed: int,
    config: PPOConfig | None = None,
    obs_mean: np.ndarray | None = None,
    obs_var: np.ndarray | None = None,
    reward_fn: RewardFn | None = None,
) -> PolicyBundle:
    """A fresh PPO (random actor). With ``obs_mean``/``obs_var`` the normaliser is fixed
    to them (``training=False``: BC's statistics); without, it tracks running stats."""
    config = config or PPOConfig()
    venv = _config_vec_env(env_id, config, seed=seed, reward_fn=reward_fn)
    frozen = obs_mean is not None
    vecnorm = VecNormalize(venv, training=not frozen, norm_obs=True, norm_reward=False)
    if frozen:
        rms = vecnorm.obs_rms
        assert isinstance(rms, RunningMeanStd)  # a Box observation space: one normaliser, not a dict of them
        rms.mean = np.asarray(obs_mean, dtype=np.float64).copy()
        rms.var = np.asarray(obs_var, dtype=np.float64).copy()
        rms.count = 1e6
    model = BCRegularizedPPO(
        "MlpPolicy",
        vecnorm,
        seed=seed,
        verbose=0,
        device="cpu",
        policy_kwargs=config.policy_kwargs(),
        **config.ppo_kwargs(),
    )
    model.configure()
    return PolicyBundle(model=model, vecnorm=vecnorm, config=config)


def saved_ppo_config(directory: str | Path) -> PPOConfig | None:
    """The ``PPOConfig`` saved with a policy (``ppo_config.json``), or None without one."""
    cfg_path = Path(directory) / "ppo_config.json"
    if not cfg_path.exists():
        return None
    raw = json.loads(cfg_path.read_text())
    for k in ("pi_layers", "vf_layers"):
        raw[k] = tuple(raw[k])
    for k in RETIRED_PPO_FIELDS:  # saved by earlier versions; the policy itself is unchanged
        raw.pop(k, None)
    return PPOConfig(**raw)


RETIRED_PPO_FIELDS = ("reward_disagreement",)
"""``ppo_config.json`` fields of earlier versions that no longer exist (they shaped the
reward PPO trained on, not the policy): dropped when a saved policy is loaded."""


def load_bundle(
    directory: str | Path,
    env_id: str,
    *,
    seed: int,
    reward_fn: RewardFn | None = None,
    config: PPOConfig | None = None,
) -> PolicyBundle:
    """Load ``policy.zip`` + ``vecnormalize.pkl`` from a policy directory onto new envs."""
    directory = Path(directory)
    zip_path, norm_path = directory / "policy.zip", directory / "vecnormalize.pkl"
    for p in (zip_path, norm_path):
        if not p.exists():
            raise FileNotFoundError(
                f"{directory} is not a policy directory: {p.name} is missing (make one with `trainer.bc.clone`)"
            )
    if config is None:
        config = saved_ppo_config(directory) or PPOConfig()
    venv = _config_vec_env(env_id, config, seed=seed, reward_fn=reward_fn)
    vecnorm = VecNormalize.load(str(norm_path), venv)
    vecnorm.norm_reward = False
    model = BCRegularizedPPO.load(zip_path, env=vecnorm, device="cpu", **config.ppo_kwargs())
    model.set_random_seed(seed)
    model.configure()
    return PolicyBundle(model=model, vecnorm=vecnorm, config=config)


def reward_fn_of(reward_model: Any) -> RewardFn | None:
    """The scorer PPO sees for a ``RewardModel`` (its normalised ensemble mean); None → true reward."""
    if reward_model is None:
        return None
    return lambda obs, actions: reward_model.step_rewards(obs, actions, normalized=True)


def finetune(
    policy: str | Path | PolicyBundle,
    reward_model: Any,
    env_id: str,
    total_timesteps: int,
    *,
    seed: int = 0,
    config: PPOConfig | None = None,
    value_warmup_timesteps: int = 20_000,
    bc_obs: np.ndarray | None = None,
    bc_actions: np.ndarray | None = None,
    bc_coef: float = 0.0,
    bc_decay_timesteps: int = 200_000,
    bc_floor: float = 0.0,
    out_dir: str | Path | None = None,
) -> PolicyBundle:
    """Run PPO for ``total_timesteps`` on ``reward_model``'s normalised reward.

    :param policy: a policy directory (BC output or a previous round) or a bundle to
        continue (its reward function is swapped for ``reward_model``'s).
    :param reward_model: a ``trainer.reward_model.RewardModel``, or None for the env's
        true reward (the upper-bound baseline).
    :param bc_obs: demo observations, raw (they are normalised with the bundle's stats);
        with ``bc_actions`` and ``bc_coef`` > 0 they feed the decaying BC term.
    :param out_dir: when given, the bundle is saved there afterwards.
    """
    torch.set_num_threads(1)
    bundle = policy if isinstance(policy, PolicyBundle) else load_bundle(policy, env_id, seed=seed, config=config)
    bundle.reward_env.set_reward_fn(reward_fn_of(reward_model))
    norm_obs = None if bc_obs is None else bundle.vecnorm.normalize_obs(np.asarray(bc_obs, dtype=np.float32))
    assert norm_obs is None or isinstance(norm_obs, np.ndarray)  # an array in, an array out (dicts: dict spaces)
    bundle.model.configure(
        value_warmup_timesteps=value_warmup_timesteps,
        bc_obs=norm_obs,
        bc_actions=bc_actions,
        bc_coef=bc_coef,
        bc_decay_timesteps=bc_decay_timesteps,
        bc_floor=bc_floor,
        bc_seed=seed,
    )
    bundle.model.learn(total_timesteps=int(total_timesteps), reset_num_timesteps=False)
    if out_dir is not None:
        bundle.save(out_dir)
    return bundle
