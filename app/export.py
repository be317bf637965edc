"""Label export as JSON, JSONL or CSV: one streaming generator behind the API and ``preflab export``.

Rows are read in batches by label id (keyset paging: each batch is ``id > last``), so an
export of millions of labels holds one batch in memory and never an OFFSET scan. The
caller passes a read-only session: on SQLite it does not take the write lock, so
labellers keep answering while an export streams; on PostgreSQL the export runs in one
REPEATABLE READ snapshot, so its rows are consistent with each other.

Each row carries ``schema_version``; bump it when a field changes meaning.
"""

from __future__ import annotations

import csv
import datetime as dt
import io
import json
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any, Literal

from sqlalchemy import select
from sqlalchemy.orm import Session, aliased

from app.contract.choices import SLIGHT_TARGET, preference_target
from app.experiment_config import experiment_settings
from app.models import Clip, Comparison, Experiment, Label, Labeller, Participant, Round
from app.quality import labeller_weights

SCHEMA_VERSION = 1
FORMATS = ("jsonl", "json", "csv")
Format = Literal["jsonl", "json", "csv"]
MEDIA_TYPES = {"jsonl": "application/x-ndjson", "json": "application/json", "csv": "text/csv; charset=utf-8"}

FIELDS = (
    "schema_version",
    "label_id",
    "experiment_id",
    "comparison_id",
    "labeller_id",
    "labeller",
    "left_clip_id",
    "right_clip_id",
    "chosen_clip_id",
    "choice",
    "response_ms",
    "created_at",
    "updated_at",
    "answered_at",
    "clip_a_id",
    "clip_b_id",
    "round_index",
    # Study links (app/studies/): the labeller's participant id on the study platform and
    # the study; null for labellers who did not come through a study link.
    "participant_id",
    "study_id",
    # The reward fit's view of the label (app/quality.py): the weight its labeller's labels
    # get under the experiment's settings now (0: left out), and whether they are flagged.
    "weight",
    "labeller_flagged",
    # How much better (much, slightly), on left/right labels where the experiment asks;
    # null otherwise. New columns go last: a reader by position keeps working.
    "strength",
)


@dataclass(frozen=True)
class ExportFilter:
    """Which labels: all filters are optional and combine with AND.

    ``since`` compares with ``updated_at``, so a label changed after ``since`` is
    exported again. ``offset``/``limit`` page over the filtered rows in id order.
    """

    experiment_id: int | None = None
    labeller_id: int | None = None
    since_id: int | None = None
    since: dt.datetime | None = None
    offset: int = 0
    limit: int | None = None

    def __post_init__(self) -> None:
        if self.offset < 0:
            raise ValueError("offset must be >= 0")
        if self.limit is not None and self.limit < 0:
            raise ValueError("limit must be >= 0")
        if self.since is not None and self.since.tzinfo is None:
            raise ValueError("since needs a timezone, e.g. 2026-12-13T10:00:00Z")


def _iso(value: dt.datetime) -> str:
    return value.astimezone(dt.UTC).isoformat().replace("+00:00", "Z")


def iter_rows(session: Session, filt: ExportFilter, batch_size: int = 1000) -> Iterator[dict[str, Any]]:
    """Export rows as dicts, oldest label first."""
    if session.get_bind().dialect.name == "postgresql" and not session.in_transaction():
        session.connection(execution_options={"isolation_level": "REPEATABLE READ"})
    rnd = aliased(Round)
    base = (
        select(
            Label.id,
            Label.experiment_id,
            Label.comparison_id,
            Label.labeller_id,
            Labeller.name,
            Label.left_clip_id,
            Label.right_clip_id,
            Label.choice,
            Label.strength,
            Label.response_ms,
            Label.created_at,
            Label.updated_at,
            Label.answered_at,
            Comparison.clip_a_id,
            Comparison.clip_b_id,
            rnd.index,
            Participant.external_id,
            Participant.study_id,
        )
        .join(Labeller, Labeller.id == Label.labeller_id)
        .join(Comparison, Comparison.id == Label.comparison_id)
        .outerjoin(rnd, rnd.id == Comparison.round_id)
        .outerjoin(Participant, Participant.labeller_id == Label.labeller_id)
        .order_by(Label.id)
    )
    if filt.experiment_id is not None:
        base = base.where(Label.experiment_id == filt.experiment_id)
    if filt.labeller_id is not None:
        base = base.where(Label.labeller_id == filt.labeller_id)
    if filt.since_id is not None:
        base = base.where(Label.id > filt.since_id)
    if filt.since is not None:
        base = base.where(Label.updated_at >= filt.since)
    remaining = filt.limit
    last_id: int | None = None
    weights: dict[int, dict[int, tuple[float, bool]]] = {}  # experiment -> labeller -> (weight, flagged)
    first = True
    while remaining is None or remaining > 0:
        size = batch_size if remaining is None else min(batch_size, remaining)
        stmt = base.limit(size)
        stmt = stmt.offset(filt.offset) if first else stmt.where(Label.id > last_id)
        first = False
        rows = session.execute(stmt).all()
        for r in rows:
            if r.experiment_id not in weights:
                weights[r.experiment_id] = _weights(session, r.experiment_id)
            weight, flagged = weights[r.experiment_id].get(r.labeller_id, (1.0, False))
            chosen = r.left_clip_id if r.choice == "left" else r.right_clip_id if r.choice == "right" else None
            yield {
                "schema_version": SCHEMA_VERSION,
                "label_id": r.id,
                "experiment_id": r.experiment_id,
                "comparison_id": r.comparison_id,
                "labeller_id": r.labeller_id,
                "labeller": r.name,
                "left_clip_id": r.left_clip_id,
                "right_clip_id": r.right_clip_id,
                "chosen_clip_id": chosen,
                "choice": r.choice,
                "response_ms": r.response_ms,
                "created_at": _iso(r.created_at),
                "updated_at": _iso(r.updated_at),
                "answered_at": _iso(r.answered_at) if r.answered_at is not None else None,
                "clip_a_id": r.clip_a_id,
                "clip_b_id": r.clip_b_id,
                "round_index": r.index,
                "participant_id": r.external_id,
                "study_id": r.study_id,
                "weight": round(weight, 6),
                "labeller_flagged": flagged,
                "strength": r.strength,
            }
        if len(rows) < size:
            return
        last_id = rows[-1].id
        if remaining is not None:
            remaining -= len(rows)


def _weights(session: Session, experiment_id: int) -> dict[int, tuple[float, bool]]:
    experiment = session.get(Experiment, experiment_id)
    if experiment is None:
        return {}
    return labeller_weights(session, experiment_id, experiment_settings(experiment))


FORMULA_STARTS = ("=", "+", "-", "@", "\t", "\r")
"""What a spreadsheet may read as the start of a formula (OWASP, "CSV Injection")."""


def spreadsheet_safe(value: Any) -> Any:
    """A CSV cell that no spreadsheet runs: text starting like a formula gets a leading
    single quote (OWASP's advice; the csv writer quotes and escapes the rest). Numbers
    and JSON exports are left as they are."""
    if isinstance(value, str) and value.startswith(FORMULA_STARTS):
        return "'" + value
    return value


def iter_export(session: Session, fmt: Format, filt: ExportFilter, batch_size: int = 1000) -> Iterator[str]:
    """The export as text in ``fmt``, in chunks of about 64 kB (a chunk is one network write)."""
    if fmt not in FORMATS:
        raise ValueError(f"unknown export format {fmt!r}; expected one of {', '.join(FORMATS)}")
    pending: list[str] = []
    size = 0
    for piece in _pieces(session, fmt, filt, batch_size):
        pending.append(piece)
        size += len(piece)
        if size >= 64_000:
            yield "".join(pending)
            pending, size = [], 0
    if pending:
        yield "".join(pending)


def _pieces(session: Session, fmt: Format, filt: ExportFilter, batch_size: int) -> Iterator[str]:
    rows = iter_rows(session, filt, batch_size)
    if fmt == "jsonl":
        for row in rows:
            yield json.dumps(row, separators=(",", ":")) + "\n"
    elif fmt == "json":
        # A JSON array, streamed: "[" row ("," row)* "]".
        yield "["
        sep = "\n"
        for row in rows:
            yield sep + json.dumps(row, separators=(",", ":"))
            sep = ",\n"
        yield "\n]\n"
    else:
        buf = io.StringIO()
        writer = csv.DictWriter(buf, fieldnames=FIELDS, lineterminator="\n")
        writer.writeheader()
        for row in rows:
            writer.writerow({k: spreadsheet_safe(v) for k, v in row.items()})
            yield buf.getvalue()
            buf.seek(0)
            buf.truncate()
        yield buf.getvalue()


def preference_rows(session: Session, filt: ExportFilter) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """The labels of ``filt`` for a dataset of preferences (``preflab export --format
    minari``), and the clips they name, by clip id.

    Each label is its export row (``iter_rows``) plus ``target``, the probability that the
    left clip is the better one (``app.contract.choices.preference_target``: 1, 0, 0.5, the
    experiment's ``slight_preference_target`` or 1 minus it for a "slightly" label, or None
    for cant_tell and skip), and ``is_gold``. Each clip: ``clip_id``, ``key``,
    ``segment_path`` (relative to the data dir, or None), ``n_steps``, ``true_return`` and
    ``round_index`` (its round; None if none). Both are lists in memory: a dataset's files
    are written whole anyway.
    """
    labels = list(iter_rows(session, filt))
    gold: set[int] = set()
    comparison_ids = sorted({r["comparison_id"] for r in labels})
    clip_ids = sorted({c for r in labels for c in (r["left_clip_id"], r["right_clip_id"])})
    for chunk in _chunks(comparison_ids):
        gold.update(session.scalars(select(Comparison.id).where(Comparison.id.in_(chunk), Comparison.is_gold)))
    slight: dict[int, float] = {}
    for r in labels:
        if r["experiment_id"] not in slight:
            experiment = session.get(Experiment, r["experiment_id"])
            slight[r["experiment_id"]] = (
                experiment_settings(experiment).slight_preference_target if experiment else SLIGHT_TARGET
            )
        found = preference_target(
            r["choice"], r["left_clip_id"], r["right_clip_id"], r["strength"], slight_target=slight[r["experiment_id"]]
        )
        r["target"] = None if found is None else found[2]
        r["is_gold"] = r["comparison_id"] in gold
    rnd = aliased(Round)
    clips: list[dict[str, Any]] = []
    for chunk in _chunks(clip_ids):
        rows = session.execute(
            select(Clip.id, Clip.key, Clip.segment_path, Clip.n_steps, Clip.true_return, rnd.index)
            .outerjoin(rnd, rnd.id == Clip.round_id)
            .where(Clip.id.in_(chunk))
            .order_by(Clip.id)
        ).all()
        clips += [
            {"clip_id": cid, "key": key, "segment_path": path, "n_steps": n, "true_return": ret, "round_index": idx}
            for cid, key, path, n, ret, idx in rows
        ]
    return labels, clips


def _chunks(ids: list[int], size: int = 500) -> Iterator[list[int]]:
    """``ids`` in pieces small enough for one ``IN (...)`` on every backend."""
    for start in range(0, len(ids), size):
        yield ids[start : start + size]
