"""Experts: train an SB3 policy on an env's true reward, checkpoint and resume the run, load it to act.

The expert exists to make demonstrations for BC (``trainer.demos`` collects them). It is
saved as a directory::

    model.zip          the SB3 model (PPO, SAC or TD3; expert.json says which)
    vecnormalize.pkl   PPO only: the observation statistics the policy was trained with
    expert.json        provenance: algo, env id, steps, seed, eval return, wall time, command
    train_log.csv      the periodic evaluations during training (steps, wall_s, returns)

PPO experts are trained with observation normalisation (``VecNormalize``); SAC and TD3
experts on raw observations, as rl-baselines3-zoo trains them on MuJoCo.
``load_expert`` hides the difference: it always returns something with
``normalize_obs``. Training writes checkpoints (model, statistics, for SAC/TD3 the
replay buffer, and the run's state) to a separate directory so that a long run
(Humanoid takes days here) can be stopped and resumed. None of these files names a
preflab module (the JSON files hold settings; the .zip/.pkl files are SB3's), so they
load whichever module the code lives in.

One module per job:

- ``hyperparameters``: the algorithms, their settings per env, and ``ExpertConfig`` (a run's settings);
- ``checkpoints``: write, find and resume from a run's checkpoints;
- ``training``: ``train_expert``, the training loop;
- ``loading``: the bundled experts, loading a saved one, evaluating it.
"""

from trainer.experts.checkpoints import BEST_META_FILE, TRAIN_STATE_FILE, Checkpoint, latest_checkpoint
from trainer.experts.hyperparameters import (
    ALGOS,
    DEFAULT_ALGO,
    HYPERPARAMS,
    OFF_POLICY,
    PPO_HYPERPARAMS,
    ExpertConfig,
    ExpertSettingsError,
    PPOSettings,
    SACSettings,
    TD3Settings,
    check_algo,
    check_settings,
    default_algo,
    default_hyperparams,
    resolve_hyperparams,
    uses_vecnormalize,
)
from trainer.experts.loading import (
    ASSETS_DIR,
    EXPERT_META_FILE,
    MODEL_FILE,
    VECNORM_FILE,
    IdentityObsNormalizer,
    bundled_expert_dir,
    evaluate_expert,
    evaluate_policy,
    expert_normalizes_obs,
    load_expert,
    read_expert_meta,
)
from trainer.experts.training import TRAIN_LOG_FILE, ExpertResult, Log, train_expert

__all__ = [
    "ALGOS",
    "ASSETS_DIR",
    "BEST_META_FILE",
    "DEFAULT_ALGO",
    "EXPERT_META_FILE",
    "HYPERPARAMS",
    "MODEL_FILE",
    "OFF_POLICY",
    "PPO_HYPERPARAMS",
    "TRAIN_LOG_FILE",
    "TRAIN_STATE_FILE",
    "VECNORM_FILE",
    "Checkpoint",
    "ExpertConfig",
    "ExpertResult",
    "ExpertSettingsError",
    "IdentityObsNormalizer",
    "Log",
    "PPOSettings",
    "SACSettings",
    "TD3Settings",
    "bundled_expert_dir",
    "check_algo",
    "check_settings",
    "default_algo",
    "default_hyperparams",
    "evaluate_expert",
    "evaluate_policy",
    "expert_normalizes_obs",
    "latest_checkpoint",
    "load_expert",
    "read_expert_meta",
    "resolve_hyperparams",
    "train_expert",
    "uses_vecnormalize",
]
