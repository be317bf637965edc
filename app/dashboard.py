"""The operator's dashboard: one page per experiment showing whether the agent is learning.

``GET /experiments`` lists experiments for admins; ``GET /experiments/{id}/dashboard``
shows the trainer worker's phase and heartbeat, the plots of what it measured (the
``metric`` table), labelling volume and labeller agreement (the ``label`` table), each
labeller's quality with flags (app/quality.py), and the newest policy's clip. Plots are server-side SVG (app/contract/charts.py); the page reloads itself
every ``refresh`` seconds (15 by default) with a meta refresh, so it needs no script.

Only admins see it: the page is signed in with the same session cookie as the labelling
page (app/pages.py), and a labeller's session gets a 403 page.
"""

from __future__ import annotations

import datetime as dt
import json
from dataclasses import dataclass
from typing import Any
from urllib.parse import quote

from fastapi import APIRouter, Query, Request
from fastapi.responses import HTMLResponse, Response
from sqlalchemy import select
from sqlalchemy.orm import Session

from app import quality, stats
from app.api.deps import DatabaseDep
from app.contract.charts import RefLine, Series, bar_chart, format_number, line_chart
from app.contract.metrics import (
    BC_RETURN,
    EXPERT_RETURN,
    RETURN_CORR,
    REWARD_TRAIN_LOSS,
    REWARD_VAL_ACC,
    REWARD_VAL_LOSS,
    TRUE_RETURN_MEAN,
    TRUE_RETURN_STD,
)
from app.contract.settings import RUN_ONLY, LearningSettings, SettingsError, preset_values, resolve
from app.experiment_config import experiment_settings
from app.models import Experiment, Labeller
from app.pages import current_labeller, render, to_login

router = APIRouter(include_in_schema=False)

PLOTTED = (
    TRUE_RETURN_MEAN,
    TRUE_RETURN_STD,
    BC_RETURN,
    EXPERT_RETURN,
    REWARD_VAL_ACC,
    REWARD_VAL_LOSS,
    REWARD_TRAIN_LOSS,
    RETURN_CORR,
)

DEFAULT_REFRESH_S = 15


@dataclass(frozen=True)
class Chart:
    """A plot on the page: its SVG and a sentence saying how to read it."""

    key: str
    svg: Any
    caption: str


def _per_round(values: dict[int | None, float]) -> list[tuple[float, float]]:
    return sorted((float(r), v) for r, v in values.items() if r is not None)


def _reference(values: dict[int | None, float]) -> float | None:
    """An experiment-level value (BC or expert return): the row without a round, else round 0."""
    if None in values:
        return values[None]
    if 0 in values:
        return values[0]
    return None


def build_charts(session: Session, experiment_id: int) -> list[Chart]:
    """The dashboard's plots, from the ``metric`` and ``label`` tables."""
    m = stats.latest_by_round(session, experiment_id, PLOTTED)

    returns = _per_round(m[TRUE_RETURN_MEAN])
    std_by_round = m[TRUE_RETURN_STD]
    spread = [std_by_round.get(int(x)) for x, _ in returns]
    refs = []
    bc, expert = _reference(m[BC_RETURN]), _reference(m[EXPERT_RETURN])
    if expert is not None:
        refs.append(RefLine("expert (demonstrations)", expert, color="#009E73", dash="8 4"))
    if bc is not None:
        refs.append(RefLine("BC policy (before PPO)", bc, color="#D55E00", dash="3 3"))
    charts = [
        Chart(
            "return",
            line_chart(
                [
                    Series(
                        "policy, mean over eval episodes",
                        returns,
                        spread=[s or 0.0 for s in spread] if any(s is not None for s in spread) else None,
                    )
                ],
                title="True return of the policy per round",
                x_label="round",
                y_label="episode return (env reward)",
                chart_id="return",
                ref_lines=refs,
                empty_message="No evaluated round yet",
            ),
            "The environment's own reward, which the policy never trains on: it should climb from the "
            "BC line towards the expert line as the learned reward improves.",
        ),
        Chart(
            "reward_acc",
            line_chart(
                [Series("validation accuracy", _per_round(m[REWARD_VAL_ACC]))],
                title="Reward model: validation accuracy",
                x_label="round",
                y_label="share of held-out labels predicted",
                chart_id="reward_acc",
                ref_lines=[RefLine("chance", 0.5)],
                y_range=(0.0, 1.0),
                empty_message="No reward model fitted yet",
            ),
            "How often the reward model, fitted on the other labels, prefers the clip the labeller "
            "chose on held-out labels. 0.5 is guessing.",
        ),
        Chart(
            "reward_loss",
            line_chart(
                [
                    Series("training loss", _per_round(m[REWARD_TRAIN_LOSS])),
                    Series("validation loss", _per_round(m[REWARD_VAL_LOSS])),
                ],
                title="Reward model: loss",
                x_label="round",
                y_label="cross-entropy (nats per label)",
                chart_id="reward_loss",
                ref_lines=[RefLine("chance (ln 2)", 0.6931)],
                empty_message="No reward model fitted yet",
            ),
            "Bradley-Terry loss on training and held-out labels. Validation far above training means "
            "the model memorises the labels: more (or more consistent) labels help.",
        ),
        Chart(
            "return_corr",
            line_chart(
                [Series("correlation", _per_round(m[RETURN_CORR]))],
                title="Learned vs true segment return: correlation",
                x_label="round",
                y_label="correlation",
                chart_id="return_corr",
                ref_lines=[RefLine("none", 0.0)],
                y_range=(-1.0, 1.0),
                empty_message="No reward model fitted yet",
            ),
            "Correlation between the learned reward summed over each clip's segment and the "
            "environment's true return of that segment. Near 1: the labels teach the real task.",
        ),
    ]
    per_round = stats.labels_per_round(session, experiment_id)
    charts.append(
        Chart(
            "labels_round",
            bar_chart(
                [("no round" if r is None else str(r), n) for r, n in per_round],
                title="Labels per round",
                x_label="round of the pair's clips",
                y_label="labels",
                chart_id="labels_round",
                empty_message="No labels yet",
            ),
            "Labels on the pairs each round produced (every choice, skips included).",
        )
    )
    per_labeller = stats.labels_per_labeller(session, experiment_id)
    charts.append(
        Chart(
            "labels_labeller",
            bar_chart(
                per_labeller,
                title="Labels per labeller",
                x_label="labeller",
                y_label="labels",
                chart_id="labels_labeller",
                color="#CC79A7",
                empty_message="No labels yet",
            ),
            "Who labelled how much in this experiment.",
        )
    )
    return charts


def _pct(value: float | None) -> str:
    return "–" if value is None else f"{100 * value:.0f}%"


def labeller_rows(crowd: quality.ExperimentQuality, settings: LearningSettings) -> list[dict[str, Any]]:
    """The labeller table: flagged labellers first, then by reliability, as display text."""
    rows = sorted(crowd.labellers, key=lambda r: (not r.flagged, r.reliability, r.labeller_id))
    return [
        {
            "row": r,
            "gold": "–" if not r.gold_answered else f"{r.gold_correct}/{r.gold_answered} ({_pct(r.gold_accuracy)})",
            "agreement": "–" if r.agreement is None else f"{_pct(r.agreement)} of {r.shared_pairs} pairs",
            "kappa": "–" if r.kappa_mean is None else f"{r.kappa_mean:.2f}",
            "median": "–" if r.median_response_ms is None else f"{r.median_response_ms / 1000:.1f} s",
            "skips": f"{_pct(r.skip_share)} / {_pct(r.cant_tell_share)}",
            "reliability": f"{r.reliability:.2f}",
            "weight": f"{quality.fit_weight(r, settings):.2f}",
        }
        for r in rows
    ]


def settings_context(env_id: str, config: dict) -> dict:
    """The resolved settings as (name, value, where it came from) rows, or the reason the
    experiment's config does not resolve."""
    try:
        resolved = resolve(env_id, config).dump()
    except SettingsError as exc:
        return {"settings": [], "settings_error": str(exc), "settings_own": 0, "settings_preset": 0}
    preset = preset_values(env_id)
    rows = [
        (name, json.dumps(value), "experiment" if name in config else "preset" if name in preset else "default")
        for name, value in resolved.items()
        if name not in RUN_ONLY
    ]
    return {
        "settings": rows,
        "settings_error": None,
        "settings_own": sum(r[2] == "experiment" for r in rows),
        "settings_preset": sum(r[2] == "preset" for r in rows),
    }


def heartbeat_text(age_s: float | None) -> str:
    """'12 s ago', '3 min ago', '2 h ago' (or 'never')."""
    if age_s is None:
        return "never"
    if age_s < 90:
        return f"{age_s:.0f} s ago"
    if age_s < 5400:
        return f"{age_s / 60:.0f} min ago"
    if age_s < 2 * 86400:
        return f"{age_s / 3600:.1f} h ago"
    return f"{age_s / 86400:.0f} days ago"


def _forbidden(request: Request, labeller: Labeller) -> Response:
    return render(
        request,
        "message.html",
        {
            "labeller": labeller,
            "title": "Operators only",
            "message": "The dashboard is for admins. Sign in with an admin token, or ask the operator for one.",
        },
        status_code=403,
    )


@router.get("/experiments", response_class=HTMLResponse)
def experiments_index(request: Request, database: DatabaseDep) -> Response:
    """Every experiment (any status), newest first, with links to its dashboard."""
    labeller = current_labeller(request, database)
    if labeller is None:
        return to_login(request)
    if labeller.role != "admin":
        return _forbidden(request, labeller)
    with database.read_session() as session:
        experiments = list(session.scalars(select(Experiment).order_by(Experiment.id.desc())))
        rows = []
        for experiment in experiments:
            worker = stats.worker_status(session, experiment.id)
            latest = stats.current_round(session, experiment.id)
            rows.append(
                {
                    "experiment": experiment,
                    "worker": worker,
                    "heartbeat": heartbeat_text(worker.heartbeat_age_s),
                    "round": None if latest is None else latest.index,
                    "counts": stats.counts(session, experiment.id),
                }
            )
        session.expunge_all()
    return render(request, "dashboard_experiments.html", {"labeller": labeller, "rows": rows})


@router.get("/experiments/{experiment_id}/dashboard", response_class=HTMLResponse)
def dashboard(
    request: Request,
    experiment_id: int,
    database: DatabaseDep,
    refresh: int = Query(DEFAULT_REFRESH_S, ge=0, le=3600, description="Reload every N seconds; 0 = never."),
) -> Response:
    """The experiment's dashboard (admins only)."""
    labeller = current_labeller(request, database)
    if labeller is None:
        return to_login(request)
    if labeller.role != "admin":
        return _forbidden(request, labeller)
    with database.read_session() as session:
        experiment = session.get(Experiment, experiment_id)
        if experiment is None:
            return render(
                request,
                "message.html",
                {
                    "labeller": labeller,
                    "title": "No such experiment",
                    "message": f"Experiment {experiment_id} does not exist. The list is at /experiments.",
                },
                status_code=404,
            )
        now = dt.datetime.now(dt.UTC)
        worker = stats.worker_status(session, experiment_id, now=now)
        latest_round = stats.current_round(session, experiment_id)
        clip, clip_round = stats.newest_clip(session, experiment_id)
        agreement = stats.agreement(session, experiment_id)
        crowd = quality.experiment_quality(session, experiment_id)
        context = {
            "labeller": labeller,
            "experiment": experiment,
            "worker": worker,
            "heartbeat": heartbeat_text(worker.heartbeat_age_s),
            "progress_pct": None if worker.progress is None else round(100 * min(max(worker.progress, 0.0), 1.0)),
            "stale_after_s": int(stats.STALE_AFTER_S),
            "round": latest_round,
            "counts": stats.counts(session, experiment_id),
            "charts": build_charts(session, experiment_id),
            "agreement": agreement,
            "agreement_pct": None if agreement.share is None else f"{100 * agreement.share:.0f}%",
            "quality": crowd,
            "quality_rows": labeller_rows(crowd, experiment_settings(experiment)),
            "quality_rule": quality.RULE,
            "latest_metrics": [
                (name, r, format_number(v), c.strftime("%Y-%m-%d %H:%M:%S UTC"))
                for name, r, v, c in stats.latest_values(session, experiment_id)
            ],
            "clip": clip,
            "clip_round": clip_round,
            "clip_url": None if clip is None else "/media/" + quote(clip.video_path, safe="/"),
            "refresh": refresh,
            "checked_at": now.strftime("%Y-%m-%d %H:%M:%S UTC"),
            **settings_context(experiment.env_id, experiment.config or {}),
        }
        session.expunge_all()
    return render(request, "dashboard.html", context)
