"""The learned reward: an ensemble of MLPs r(obs, action) fitted to preferences.

Christiano et al. (2017), as the paper reproduces it:

- a segment's predicted return is the sum of r over its steps;
- P(a ≻ b) = 0.9·σ(R_a − R_b) + 0.05: a 10 % chance that the labeller answered at
  random, so one odd label cannot push the returns apart without bound;
- an "equal" label is the target 0.5;
- each ensemble member trains on its own bootstrap resample of the training labels;
- a held-out validation set (stable across refits: the caller passes which labels are
  validation) gives accuracy and loss per epoch, and the L2 coefficient of each member
  is adapted so that its validation loss stays between 1.1× and 1.5× its training loss;
- the RL agent sees the ensemble mean, normalised to zero mean and unit std over the
  per-step rewards of recent segments; the statistics only change on
  ``update_normalization`` (frozen while PPO scores steps).

The members are evaluated together with batched matrix products (``EnsembleLinear``),
so fitting and scoring cost one forward pass for the whole ensemble.
"""

from __future__ import annotations

import csv
import io
import itertools
import json
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from trainer.types import Segment

RANDOM_ANSWER_PROB = 0.1
_L2_MIN, _L2_MAX, _L2_FACTOR = 1e-6, 10.0, 1.1
_VAL_TRAIN_LOW, _VAL_TRAIN_HIGH = 1.1, 1.5

Preference = tuple[int, int, float]  # (segment index a, segment index b, P(a preferred))


@dataclass
class RewardModelConfig:
    """Architecture and fitting settings, saved next to the weights."""

    obs_dim: int
    act_dim: int
    n_members: int = 3
    hidden: tuple[int, ...] = (64, 64)
    lr: float = 1e-3
    batch_size: int = 64
    """Pairs per gradient step."""
    epochs: int = 40
    """Epochs per ``fit`` call; refits continue from the previous weights."""
    l2_init: float = 1.0
    """Starting L2 coefficient (on the mean squared weight) of every member."""
    random_answer_prob: float = RANDOM_ANSWER_PROB
    env_id: str | None = None


class EnsembleLinear(nn.Module):
    """``n_members`` independent linear layers applied with one batched matmul."""

    def __init__(self, n_members: int, in_features: int, out_features: int) -> None:
        super().__init__()
        bound = 1.0 / math.sqrt(in_features)
        self.weight = nn.Parameter(torch.empty(n_members, in_features, out_features).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(n_members, 1, out_features).uniform_(-bound, bound))

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (M, N, in) → (M, N, out)
        return torch.baddbmm(self.bias, x, self.weight)


class RewardEnsemble(nn.Module):
    """The network: input standardisation → M MLPs → per-member per-step reward."""

    # Buffers, registered in __init__ (Module.__getattr__ would type them Tensor | Module).
    in_mean: torch.Tensor
    in_std: torch.Tensor
    out_mean: torch.Tensor
    out_std: torch.Tensor
    member_mean: torch.Tensor
    member_std: torch.Tensor

    def __init__(self, config: RewardModelConfig) -> None:
        super().__init__()
        d = config.obs_dim + config.act_dim
        sizes = [d, *config.hidden, 1]
        layers: list[nn.Module] = []
        for i, (a, b) in enumerate(itertools.pairwise(sizes)):
            layers.append(EnsembleLinear(config.n_members, a, b))
            if i < len(sizes) - 2:
                layers.append(nn.LeakyReLU(0.01))
        self.layers = nn.Sequential(*layers)
        self.n_members = config.n_members
        self.register_buffer("in_mean", torch.zeros(d))
        self.register_buffer("in_std", torch.ones(d))
        self.register_buffer("out_mean", torch.zeros(()))
        self.register_buffer("out_std", torch.ones(()))
        # Each member's own per-step mean and std on the same recent segments: Bradley-Terry
        # fixes a member's rewards only up to an offset (and its scale only through the
        # data), so members are compared after standardising each (``step_disagreement``).
        self.register_buffer("member_mean", torch.zeros(config.n_members))
        self.register_buffer("member_std", torch.ones(config.n_members))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(N, d) shared or (M, N, d) per-member inputs → (M, N) rewards."""
        x = (x - self.in_mean) / self.in_std
        if x.dim() == 2:
            x = x.unsqueeze(0).expand(self.n_members, -1, -1)
        return self.layers(x).squeeze(-1)

    def weight_sq_norms(self) -> torch.Tensor:
        """Mean squared weight of each member, (M,): what L2 acts on.

        The mean (not the sum) keeps the coefficient's meaning independent of the layer
        sizes: at initialisation it is about 1/(3·fan_in) per layer.
        """
        total = torch.zeros(self.n_members)
        count = 0
        for layer in self.layers:
            if isinstance(layer, EnsembleLinear):
                total = total + layer.weight.pow(2).sum(dim=(1, 2))
                count += layer.weight[0].numel()
        return total / count


@dataclass
class EpochLog:
    epoch: int
    train_loss: float
    val_loss: float
    val_acc: float
    l2_mean: float


@dataclass
class FitReport:
    """What one ``fit`` call did: the per-epoch curve and its last values."""

    epochs: list[EpochLog] = field(default_factory=list)
    n_train: int = 0
    n_val: int = 0

    @property
    def train_loss(self) -> float:
        return self.epochs[-1].train_loss if self.epochs else float("nan")

    @property
    def val_loss(self) -> float:
        return self.epochs[-1].val_loss if self.epochs else float("nan")

    @property
    def val_acc(self) -> float:
        return self.epochs[-1].val_acc if self.epochs else float("nan")


def stack_segments(segments: Sequence[Segment]) -> tuple[np.ndarray, np.ndarray]:
    """(S, T, obs+act) inputs zero-padded to the longest segment, and the (S, T) step mask."""
    if not segments:
        raise ValueError("no segments given")
    t_max = max(s.n_steps for s in segments)
    d = segments[0].obs.shape[1] + segments[0].actions.shape[1]
    x = np.zeros((len(segments), t_max, d), dtype=np.float32)
    mask = np.zeros((len(segments), t_max), dtype=np.float32)
    for i, s in enumerate(segments):
        if s.obs.shape[1] + s.actions.shape[1] != d:
            raise ValueError(f"segment {i} has obs/action sizes {s.obs.shape[1]}/{s.actions.shape[1]}; all must match")
        x[i, : s.n_steps] = np.concatenate([s.obs, s.actions], axis=1)
        mask[i, : s.n_steps] = 1.0
    return x, mask


class RewardModel:
    """Ensemble reward model with Bradley-Terry fitting, normalisation and query scoring."""

    def __init__(self, config: RewardModelConfig, seed: int = 0) -> None:
        self.config = config
        torch.manual_seed(seed)
        self.net = RewardEnsemble(config)
        self.l2 = np.full(config.n_members, config.l2_init, dtype=np.float64)
        self.optimizer = torch.optim.Adam(self.net.parameters(), lr=config.lr)
        self.n_fits = 0

    # ----------------------------------------------------------------- scoring
    @torch.no_grad()
    def member_step_rewards(self, obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """(M, N) raw (unnormalised) rewards of each member."""
        x = torch.as_tensor(np.concatenate([obs, actions], axis=-1), dtype=torch.float32)
        return self.net(x.reshape(-1, x.shape[-1])).numpy()

    @torch.no_grad()
    def step_rewards(self, obs: np.ndarray, actions: np.ndarray, normalized: bool = True) -> np.ndarray:
        """The reward the agent sees for each (obs, action) row: ensemble mean, normalised."""
        r = self.member_step_rewards(obs, actions).mean(axis=0)
        if normalized:
            r = (r - float(self.net.out_mean)) / float(self.net.out_std)
        return r.astype(np.float32)

    def _disagreement(self, members: np.ndarray) -> np.ndarray:
        z = (members - self.net.member_mean.numpy()[:, None]) / self.net.member_std.numpy()[:, None]
        return z.std(axis=0)

    @torch.no_grad()
    def step_disagreement(self, obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """(N,) the std over members of each member's reward, each standardised on the
        segments of the last ``update_normalization``: about 0 where the members agree
        on how a step compares with the recent policy's steps, up to ~1 where they don't."""
        return self._disagreement(self.member_step_rewards(obs, actions)).astype(np.float32)

    @torch.no_grad()
    def member_returns(self, segments: Sequence[Segment]) -> np.ndarray:
        """(M, S) predicted return (sum of raw rewards) of each segment under each member."""
        x, mask = stack_segments(segments)
        return self._returns(torch.as_tensor(x), torch.as_tensor(mask)).numpy()

    def predicted_returns(self, segments: Sequence[Segment]) -> np.ndarray:
        """(S,) ensemble-mean predicted return of each segment."""
        return self.member_returns(segments).mean(axis=0)

    def _returns(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """x (S, T, d) or (M, S, T, d) per member → (M, S) returns."""
        m = self.net.n_members
        if x.dim() == 3:
            s, t, d = x.shape
            r = self.net(x.reshape(s * t, d)).reshape(m, s, t)
            return (r * mask.unsqueeze(0)).sum(-1)
        _, s, t, d = x.shape
        r = self.net(x.reshape(m, s * t, d)).reshape(m, s, t)
        return (r * mask).sum(-1)

    def preference_probs(self, returns_a: torch.Tensor, returns_b: torch.Tensor) -> torch.Tensor:
        """P(a ≻ b) under the noise model: (1-ε)·σ(R_a − R_b) + ε/2."""
        eps = self.config.random_answer_prob
        return (1.0 - eps) * torch.sigmoid(returns_a - returns_b) + eps / 2.0

    @torch.no_grad()
    def update_normalization(self, segments: Sequence[Segment]) -> tuple[float, float]:
        """Re-centre the agent's reward on these (recent) segments' steps; returns (mean, std)."""
        obs = np.concatenate([s.obs for s in segments])
        actions = np.concatenate([s.actions for s in segments])
        members = self.member_step_rewards(obs, actions)
        r = members.mean(axis=0)
        mean, std = float(r.mean()), float(r.std())
        self.net.out_mean.fill_(mean)
        self.net.out_std.fill_(max(std, 1e-6))
        self.net.member_mean.copy_(torch.as_tensor(members.mean(axis=1)))
        self.net.member_std.copy_(torch.as_tensor(np.maximum(members.std(axis=1), 1e-6)))
        return mean, std

    # ----------------------------------------------------------------- fitting
    def _set_input_stats(self, x: np.ndarray, mask: np.ndarray) -> None:
        rows = x[mask > 0]
        self.net.in_mean.copy_(torch.as_tensor(rows.mean(axis=0)))
        self.net.in_std.copy_(torch.as_tensor(np.maximum(rows.std(axis=0), 1e-2)))

    def _ce(self, probs: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """Cross-entropy per element, target = P(a preferred)."""
        return -(target * torch.log(probs) + (1.0 - target) * torch.log1p(-probs))

    def fit(
        self,
        segments: Sequence[Segment],
        prefs: Sequence[Preference],
        *,
        rng: np.random.Generator,
        val_mask: Sequence[bool] | np.ndarray | None = None,
        weights: Sequence[float] | np.ndarray | None = None,
        epochs: int | None = None,
        log_path: str | Path | None = None,
        round_index: int | None = None,
    ) -> FitReport:
        """Fit every member on its bootstrap of the training labels; log per epoch.

        :param prefs: ``(a, b, target)`` with indices into ``segments``; make them with
            ``app.contract.choices.preference_target``.
        :param val_mask: True for labels held out for validation. Keep it stable across
            refits (decide it once per label), otherwise validation leaks into training.
        :param log_path: a CSV that gains one row per epoch (round, epoch, losses, acc).
        """
        if not prefs:
            raise ValueError("no usable preferences to fit (every label was cant_tell/skip?)")
        torch.set_num_threads(1)
        epochs = self.config.epochs if epochs is None else int(epochs)
        x_np, mask_np = stack_segments(segments)
        self._set_input_stats(x_np, mask_np)
        x, mask = torch.as_tensor(x_np), torch.as_tensor(mask_np)
        pa = np.array([p[0] for p in prefs], dtype=np.int64)
        pb = np.array([p[1] for p in prefs], dtype=np.int64)
        y = np.array([p[2] for p in prefs], dtype=np.float32)
        if pa.min() < 0 or pb.min() < 0 or max(pa.max(), pb.max()) >= len(segments):
            raise ValueError("a preference refers to a segment index outside the segments given")
        val = np.zeros(len(prefs), dtype=bool) if val_mask is None else np.asarray(val_mask, dtype=bool)
        if len(val) != len(prefs):
            raise ValueError(f"val_mask has {len(val)} entries for {len(prefs)} preferences")
        w = np.ones(len(prefs), dtype=np.float32) if weights is None else np.asarray(weights, dtype=np.float32)
        if len(w) != len(prefs) or not np.all(np.isfinite(w)) or (w < 0).any():
            raise ValueError(f"weights must be {len(prefs)} finite numbers >= 0")
        kept = w > 0
        if not kept.any():
            raise ValueError("every preference weighs 0: all of their labellers are left out (flagged?)")
        train_idx, val_idx = np.flatnonzero(~val & kept), np.flatnonzero(val & kept)
        if len(train_idx) == 0:
            raise ValueError("every preference is in the validation split; nothing left to train on")
        # Equal weights (the usual case: one labeller, or a synthetic teacher) take the plain mean.
        w_t = None if np.all(w[kept] == w[kept][0]) else torch.as_tensor(w)
        m, bs = self.net.n_members, self.config.batch_size
        boot = rng.integers(0, len(train_idx), size=(m, len(train_idx)))
        member_pairs = train_idx[boot]  # (M, n_train): each member's bootstrap resample
        pa_t, pb_t, y_t = torch.as_tensor(pa), torch.as_tensor(pb), torch.as_tensor(y)
        report = FitReport(n_train=len(train_idx), n_val=len(val_idx))
        self.net.train()
        for epoch in range(epochs):
            order = np.stack([rng.permutation(len(train_idx)) for _ in range(m)])
            shuffled = np.take_along_axis(member_pairs, order, axis=1)
            sums = torch.zeros(m)
            count = 0
            for start in range(0, shuffled.shape[1], bs):
                idx = torch.as_tensor(shuffled[:, start : start + bs])  # (M, B)
                ra = self._returns(x[pa_t[idx]], mask[pa_t[idx]])
                rb = self._returns(x[pb_t[idx]], mask[pb_t[idx]])
                ce_each = self._ce(self.preference_probs(ra, rb), y_t[idx])  # (M, B)
                if w_t is None:
                    ce = ce_each.mean(dim=1)  # (M,)
                else:
                    wb = w_t[idx]
                    ce = (ce_each * wb).sum(dim=1) / wb.sum(dim=1)
                l2 = torch.as_tensor(self.l2, dtype=torch.float32) * self.net.weight_sq_norms()
                loss = (ce + l2).sum()
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                self.optimizer.step()
                sums += ce.detach() * idx.shape[1]
                count += idx.shape[1]
            train_ce = (sums / max(count, 1)).numpy()
            val_ce, val_acc = self._validate(
                x, mask, pa[val_idx], pb[val_idx], y[val_idx], None if w_t is None else w[val_idx]
            )
            if val_ce is not None:
                ratio = val_ce / np.maximum(train_ce, 1e-8)
                self.l2 = np.where(ratio > _VAL_TRAIN_HIGH, self.l2 * _L2_FACTOR, self.l2)
                self.l2 = np.where(ratio < _VAL_TRAIN_LOW, self.l2 / _L2_FACTOR, self.l2)
                self.l2 = np.clip(self.l2, _L2_MIN, _L2_MAX)
            report.epochs.append(
                EpochLog(
                    epoch=epoch,
                    train_loss=float(train_ce.mean()),
                    val_loss=float(val_ce.mean()) if val_ce is not None else float("nan"),
                    val_acc=val_acc,
                    l2_mean=float(self.l2.mean()),
                )
            )
        self.net.eval()
        self.n_fits += 1
        if log_path is not None:
            _append_epoch_csv(Path(log_path), report, round_index if round_index is not None else self.n_fits - 1)
        return report

    @torch.no_grad()
    def _validate(
        self,
        x: torch.Tensor,
        mask: torch.Tensor,
        pa: np.ndarray,
        pb: np.ndarray,
        y: np.ndarray,
        w: np.ndarray | None = None,
    ) -> tuple[np.ndarray | None, float]:
        """Per-member validation CE (M,) and the ensemble's accuracy on non-equal labels,
        both weighted by ``w`` where given."""
        if len(pa) == 0:
            return None, float("nan")
        ra = self._returns(x[torch.as_tensor(pa)], mask[torch.as_tensor(pa)])
        rb = self._returns(x[torch.as_tensor(pb)], mask[torch.as_tensor(pb)])
        probs = self.preference_probs(ra, rb)
        ce_each = self._ce(probs, torch.as_tensor(y))
        if w is None:
            ce = ce_each.mean(dim=1).numpy()
        else:
            ce = ((ce_each * torch.as_tensor(w)).sum(dim=1) / float(w.sum())).numpy()
        decided = y != 0.5
        if not decided.any():
            return ce, float("nan")
        p_mean = probs.mean(dim=0).numpy()
        right = (p_mean[decided] > 0.5) == (y[decided] > 0.5)
        acc = float(np.mean(right)) if w is None else float(np.average(right, weights=w[decided]))
        return ce, acc

    # ----------------------------------------------------------------- persistence
    def save(self, directory: str | Path) -> Path:
        """Write ``reward_model.pt`` (weights + normalisers), ``reward_optimizer.pt`` (Adam's
        state, so that a resumed run fits on as an uninterrupted one) and ``reward_model.json``."""
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        # Serialised in memory, then written by Python: on a full disk torch.save to a path
        # fails with an obscure "unexpected pos" RuntimeError, a Python write with ENOSPC.
        weights = io.BytesIO()
        torch.save(self.net.state_dict(), weights)
        (directory / "reward_model.pt").write_bytes(weights.getvalue())
        state = io.BytesIO()
        torch.save(self.optimizer.state_dict(), state)
        (directory / "reward_optimizer.pt").write_bytes(state.getvalue())
        meta = {"config": asdict(self.config), "l2": self.l2.tolist(), "n_fits": self.n_fits}
        (directory / "reward_model.json").write_text(json.dumps(meta, indent=2))
        return directory

    @classmethod
    def load(cls, directory: str | Path) -> RewardModel:
        directory = Path(directory)
        cfg_path, w_path = directory / "reward_model.json", directory / "reward_model.pt"
        if not cfg_path.exists() or not w_path.exists():
            raise FileNotFoundError(
                f"{directory} holds no reward model (expected reward_model.json and reward_model.pt)"
            )
        meta = json.loads(cfg_path.read_text())
        cfg = meta["config"]
        cfg["hidden"] = tuple(cfg["hidden"])
        model = cls(RewardModelConfig(**cfg))
        missing, unexpected = model.net.load_state_dict(torch.load(w_path, weights_only=True), strict=False)
        # Models saved before the per-member statistics existed load with them neutral
        # (mean 0, std 1) until the next update_normalization.
        missing = [k for k in missing if k not in ("member_mean", "member_std")]
        if missing or unexpected:
            raise ValueError(
                f"{w_path} does not match its reward_model.json (missing {missing}, unexpected {unexpected})"
            )
        opt_path = directory / "reward_optimizer.pt"
        if opt_path.exists():  # models saved before it was kept start a fresh Adam
            model.optimizer.load_state_dict(torch.load(opt_path, weights_only=True))
        model.net.eval()
        model.l2 = np.asarray(meta["l2"], dtype=np.float64)
        model.n_fits = int(meta.get("n_fits", 0))
        return model


def _append_epoch_csv(path: Path, report: FitReport, round_index: int) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    new = not path.exists()
    with path.open("a", newline="") as f:
        w = csv.writer(f)
        if new:
            w.writerow(["round", "epoch", "train_loss", "val_loss", "val_acc", "l2_mean", "n_train", "n_val"])
        for e in report.epochs:
            w.writerow(
                [round_index, e.epoch, e.train_loss, e.val_loss, e.val_acc, e.l2_mean, report.n_train, report.n_val]
            )


def return_correlation(model: RewardModel, segments: Sequence[Segment]) -> float:
    """Pearson correlation of predicted and true segment returns (NaN if undefined)."""
    if len(segments) < 2:
        return float("nan")
    pred = model.predicted_returns(segments)
    true = np.array([s.true_return for s in segments])
    if pred.std() == 0 or true.std() == 0:
        return float("nan")
    return float(np.corrcoef(pred, true)[0, 1])


def select_pairs(
    model: RewardModel | None,
    segments: Sequence[Segment],
    n_pairs: int,
    *,
    rng: np.random.Generator,
    candidates_factor: int = 10,
    strategy: str = "disagreement",
    exclude: set[tuple[int, int]] | None = None,
) -> list[tuple[int, int]]:
    """Choose ``n_pairs`` pairs of segment indices to ask about.

    ``uniform`` takes random distinct pairs. ``disagreement`` draws
    ``candidates_factor × n_pairs`` random candidates and keeps those whose predicted
    preference varies most across the ensemble members (Christiano et al.). Pairs in
    ``exclude`` (either order) are never returned. Without a model, disagreement falls
    back to uniform (round 0 has no reward model yet).
    """
    if strategy not in ("disagreement", "uniform"):
        raise ValueError(f"unknown query strategy {strategy!r}; use 'disagreement' or 'uniform'")
    n = len(segments)
    if n < 2 or n_pairs <= 0:
        return []
    exclude = exclude or set()
    n_cand = n_pairs * (candidates_factor if strategy == "disagreement" and model is not None else 1)
    max_pairs = n * (n - 1) // 2
    n_cand = min(n_cand, max_pairs - len(exclude))
    seen: set[tuple[int, int]] = set()
    cands: list[tuple[int, int]] = []
    attempts = 0
    while len(cands) < n_cand and attempts < 50 * max(n_cand, 1):
        attempts += 1
        i, j = (int(v) for v in rng.choice(n, size=2, replace=False))
        key = (min(i, j), max(i, j))
        if key in seen or key in exclude or (key[1], key[0]) in exclude:
            continue
        seen.add(key)
        cands.append((i, j))
    if strategy == "uniform" or model is None or len(cands) <= n_pairs:
        return cands[:n_pairs]
    returns = torch.as_tensor(model.member_returns(segments))  # (M, S)
    ci = torch.as_tensor([c[0] for c in cands])
    cj = torch.as_tensor([c[1] for c in cands])
    probs = model.preference_probs(returns[:, ci], returns[:, cj])  # (M, C)
    var = probs.var(dim=0, unbiased=False).numpy()
    top = np.argsort(-var, kind="stable")[:n_pairs]
    return [cands[k] for k in top]


def pair_disagreement(model: RewardModel, segments: Sequence[Segment], pairs: Sequence[tuple[int, int]]) -> np.ndarray:
    """Variance across members of P(a ≻ b) for each pair: the query priority."""
    if not pairs:
        return np.zeros(0)
    returns = torch.as_tensor(model.member_returns(segments))
    ci = torch.as_tensor([p[0] for p in pairs])
    cj = torch.as_tensor([p[1] for p in pairs])
    return model.preference_probs(returns[:, ci], returns[:, cj]).var(dim=0, unbiased=False).numpy()
