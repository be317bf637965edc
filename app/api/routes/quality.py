"""How well each labeller labels an experiment (admin only); the numbers come from app/quality.py."""

from __future__ import annotations

from fastapi import APIRouter
from pydantic import BaseModel, Field

from app import quality
from app.api.deps import AdminUser, ReadSessionDep
from app.api.routes.experiments import get_experiment
from app.experiment_config import experiment_settings

router = APIRouter(prefix="/experiments", tags=["quality"])


class LabellerQualityPublic(BaseModel):
    labeller_id: int
    name: str
    labels: int = Field(description="Every label, skips included.")
    answered: int = Field(description="Labels that state a preference (left, right, equal).")
    gold_answered: int = Field(description="Answers on gold pairs.")
    gold_correct: int = Field(description="Of those, the ones matching the known answer.")
    gold_accuracy: float | None = Field(description="gold_correct / gold_answered; null without gold answers.")
    shared_pairs: int = Field(description="Pairs answered by this labeller and at least one other.")
    agreement: float | None = Field(
        description="Share of (own answer, another's answer) couples on shared pairs that are the same."
    )
    kappa_mean: float | None = Field(
        description=f"Mean Cohen's kappa with each labeller sharing at least {quality.MIN_SHARED_FOR_KAPPA} pairs."
    )
    median_response_ms: float | None = Field(description="Median answer time the page reported.")
    skip_share: float | None
    cant_tell_share: float | None
    reliability: float = Field(description="Estimated chance an answer is right (Beta posterior mean; see rule).")
    flagged: bool
    flag_reason: str | None
    weight: float = Field(
        description="The weight of their labels in the reward fit under the experiment's settings "
        "(reliability_weights, drop_flagged_labellers); 0: left out."
    )


class PairKappaPublic(BaseModel):
    labeller_a_id: int
    labeller_b_id: int
    shared: int
    kappa: float | None


class QualityPublic(BaseModel):
    data: list[LabellerQualityPublic]
    count: int
    alpha: float | None = Field(
        description="Krippendorff's alpha (nominal) over every pair with two or more answers; null if none."
    )
    alpha_pairs: int = Field(description="The pairs alpha is computed over.")
    kappas: list[PairKappaPublic] = Field(
        description=f"Cohen's kappa of each two labellers sharing at least {quality.MIN_SHARED_FOR_KAPPA} pairs."
    )
    rule: str = Field(description="How reliability and flagged are decided.")


@router.get("/{experiment_id}/labellers/quality")
def labeller_quality(experiment_id: int, _admin: AdminUser, session: ReadSessionDep) -> QualityPublic:
    """Per labeller: labels, gold accuracy, agreement, answer time, reliability and flag; the experiment's alpha."""
    settings = experiment_settings(get_experiment(session, experiment_id))
    q = quality.experiment_quality(session, experiment_id)
    return QualityPublic(
        data=[LabellerQualityPublic(**row.__dict__, weight=quality.fit_weight(row, settings)) for row in q.labellers],
        count=len(q.labellers),
        alpha=q.alpha,
        alpha_pairs=q.alpha_pairs,
        kappas=[PairKappaPublic(**k.__dict__) for k in q.kappas],
        rule=quality.RULE,
    )
