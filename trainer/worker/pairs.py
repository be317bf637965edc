"""The experiment's queue of pairs to label: a round's pairs chosen (as the in-process
run chooses them, ranked by the reward ensemble's disagreement) and inserted, never more
than ``max_backlog`` open, and earlier rounds' unstarted pairs retired once the new ones
are in. The main loop and the heartbeat thread both publish: one decides at a time
(``lock``)."""

from __future__ import annotations

import logging
import threading
from typing import Any

import numpy as np
from sqlalchemy import delete, exists, func, select

from app.contract.choices import SKIP
from app.contract.settings import LearningSettings
from app.db import Database
from app.models import Assignment, Comparison, Label
from trainer.types import Segment

log = logging.getLogger("preflab.worker")


class PairQueue:
    """One experiment's comparison rows: how many are open, publishing more, retiring stale ones."""

    def __init__(self, db: Database, experiment_id: int, name: str, config: LearningSettings) -> None:
        self.db = db
        self.experiment_id = experiment_id
        self.name = name
        self.config = config
        self.lock = threading.RLock()  # publishing pairs, and deciding how many (the top-up)

    def open_pairs(self, s: Any) -> int:
        """Pairs still wanting labels that nobody has skipped: the queue the backlog bounds
        and the top-up refills. A skipped pair stays open for other labellers but is not
        counted, or a lone labeller who skips would be left with nothing new to label.
        Gold pairs (app/gold.py) are not counted either: they are open for every labeller
        forever, and the round's own pairs are what its labels need."""
        return int(s.scalar(self.open_pairs_query()) or 0)

    def open_pairs_query(self) -> Any:
        return (
            select(func.count())
            .select_from(Comparison)
            .where(
                Comparison.experiment_id == self.experiment_id,
                Comparison.is_gold == False,  # noqa: E712
                Comparison.labels_done < Comparison.labels_wanted,
                ~exists().where(Label.comparison_id == Comparison.id, Label.choice == SKIP),
            )
        )

    def insert_comparisons(
        self, round_id: int, pairs: list[tuple[int, int, float]], gold: dict[tuple[int, int], int] | None = None
    ) -> int:
        """Insert (clip_a, clip_b, priority) pairs not already present; returns how many were new.
        ``gold`` makes the pairs it names gold pairs, its value the better clip's id (app/gold.py)."""
        if not pairs:
            return 0
        gold = gold or {}
        cfg = self.config
        ids = sorted({p[0] for p in pairs} | {p[1] for p in pairs})
        with self.db.session() as s:
            existing = {
                tuple(row)
                for row in s.execute(
                    select(Comparison.clip_a_id, Comparison.clip_b_id).where(
                        Comparison.experiment_id == self.experiment_id,
                        Comparison.clip_a_id.in_(ids),
                        Comparison.clip_b_id.in_(ids),
                    )
                )
            }
            new = [
                Comparison(
                    experiment_id=self.experiment_id,
                    clip_a_id=a,
                    clip_b_id=b,
                    round_id=round_id,
                    priority=float(priority),
                    labels_wanted=cfg.labels_per_pair,
                    **_gold_fields(a, b, gold.get((a, b))),
                )
                for a, b, priority in pairs
                if (a, b) not in existing and (b, a) not in existing
            ]
            s.add_all(new)
        return len(new)

    def publish_pairs(
        self,
        r: int,
        round_id: int,
        clip_ids: list[int],
        segments: list[Segment],
        n_pairs: int,
        model: Any = None,
        rng: np.random.Generator | None = None,
    ) -> int:
        """Choose up to ``n_pairs`` new pairs among policy ``r``'s clips and insert them,
        ranked by ``model``'s disagreement (the reward model the pairs are chosen by)."""
        with self.lock:  # the heartbeat thread tops up too
            return self._publish_pairs(r, round_id, clip_ids, segments, n_pairs, model, rng)

    def _publish_pairs(
        self,
        r: int,
        round_id: int,
        clip_ids: list[int],
        segments: list[Segment],
        n_pairs: int,
        model: Any,
        rng: np.random.Generator | None,
    ) -> int:
        # The new pairs are committed before the stale ones are retired, in a separate
        # transaction: retiring first left labellers with "nothing to label" until the
        # insert landed (8-61 of ~1,450 asks around round changes on PostgreSQL, found by
        # benchmarks/bench_load.py). Between the two commits both rounds' pairs are open,
        # newest first by priority, so the backlog may briefly exceed ``max_backlog`` by
        # the pairs about to be retired; the room is planned as if they were gone already.
        # A worker killed between the commits inserts no pair twice when it publishes
        # again (this round's pairs are excluded, and inserts skip existing clip pairs),
        # and the retirement it then does deletes only pairs nobody has touched.
        from trainer.reward_model import pair_disagreement, select_pairs

        cfg = self.config
        with self.db.read_session() as s:
            # Open first, then retirable: a label or claim landing in between only shrinks the room.
            open_now = self.open_pairs(s)
            retirable = int(s.scalar(select(func.count()).select_from(Comparison).where(*self._stale(round_id))) or 0)
            room = cfg.max_backlog - (open_now - retirable)
            index = {cid: i for i, cid in enumerate(clip_ids)}
            taken = {
                (index[a], index[b])
                for a, b in s.execute(
                    select(Comparison.clip_a_id, Comparison.clip_b_id).where(Comparison.round_id == round_id)
                )
                if a in index and b in index
            }
        n = min(n_pairs, room)
        added = 0
        if n > 0:
            rng = rng if rng is not None else np.random.default_rng([cfg.seed, r, len(taken)])
            strategy = cfg.query_strategy if model is not None else "uniform"
            pairs = select_pairs(
                model, segments, n, rng=rng, candidates_factor=cfg.candidates_factor, strategy=strategy, exclude=taken
            )
            prio = pair_disagreement(model, segments, pairs) if model is not None else np.zeros(len(pairs))
            # Newer rounds first; within a round, most-disagreed first.
            rows = [(clip_ids[i], clip_ids[j], r * 10.0 + float(p)) for (i, j), p in zip(pairs, prio)]
            added = self.insert_comparisons(round_id, rows)
            self._publish_gold(r, round_id, clip_ids, segments, added, exclude=taken | set(pairs), rng=rng)
        if retirable:  # else nothing is stale, and nothing can push the backlog past its bound
            self.retire_stale_pairs(round_id, trim=added)
        return added

    def _publish_gold(
        self,
        r: int,
        round_id: int,
        clip_ids: list[int],
        segments: list[Segment],
        added: int,
        exclude: set[tuple[int, int]],
        rng: np.random.Generator,
    ) -> int:
        """The worker's own gold pairs (``auto_gold_share`` of the ``added`` new pairs;
        the rule: trainer/worker/gold.py) among the same clips; returns how many."""
        from trainer.worker.gold import fall_gold_pairs

        want = round(self.config.auto_gold_share * added)
        if want <= 0:
            return 0
        chosen = fall_gold_pairs(segments, want, rng, exclude=exclude)
        rows = [(clip_ids[i], clip_ids[j], r * 10.0) for i, j, _ in chosen]
        better = {(clip_ids[i], clip_ids[j]): clip_ids[u] for i, j, u in chosen}
        made = self.insert_comparisons(round_id, rows, gold=better) if rows else 0
        if made:
            log.info(
                "[%s] round %d: %d gold pairs of its own (an upright clip against an early fall)", self.name, r, made
            )
        return made

    def _unstarted(self) -> tuple[Any, ...]:
        """Pairs nobody has touched (no lease, no label, not gold): safe to delete."""
        return (
            Comparison.experiment_id == self.experiment_id,
            Comparison.is_gold == False,  # noqa: E712  (gold pairs never retire)
            Comparison.labels_done == 0,
            ~exists().where(Assignment.comparison_id == Comparison.id),
            ~exists().where(Label.comparison_id == Comparison.id),
        )

    def _stale(self, round_id: int) -> tuple[Any, ...]:
        """Unstarted pairs of rounds other than ``round_id``: a stale policy's, to retire."""
        return (*self._unstarted(), Comparison.round_id != round_id)

    def _delete_unclaimed(self, s: Any, where: tuple[Any, ...], limit: int | None = None, order: Any = ()) -> int:
        """Delete the pairs matching ``where`` that no labeller is claiming; returns how many.

        On PostgreSQL a labeller may be claiming one of these pairs right now (its row
        locked, its assignment not yet committed): a plain DELETE waited for that lock,
        deleted the pair anyway, and the cascade took the new assignment with it (the
        labeller's answer then got a 404; found by benchmarks/bench_load.py). So lock the
        pairs nobody is claiming (SKIP LOCKED, as app/assignment.py claims), then delete
        them with the conditions re-checked in a new statement, which sees every claim
        committed before our locks. SQLite holds the write lock already."""
        query = select(Comparison.id).where(*where).order_by(*order)
        if limit is not None:
            query = query.limit(limit)
        ids = s.scalars(query.with_for_update(skip_locked=True)).all()
        if not ids:
            return 0
        return int(s.execute(delete(Comparison).where(Comparison.id.in_(ids), *where)).rowcount or 0)

    def retire_stale_pairs(self, round_id: int, trim: int = 0) -> int:
        """Delete earlier rounds' unstarted pairs (called after this round's pairs are in).

        A stale pair a labeller claimed after the publish planned its room survives (a
        claimed pair is never deleted) and would push the backlog past ``max_backlog``;
        up to ``trim`` of this round's unstarted pairs, the lowest-priority ones, then go
        instead, so the bound holds once the stale pairs are gone. ``trim`` is the number
        just inserted: only they can have caused the excess. Returns the pairs retired."""
        with self.db.session() as s:
            retired = self._delete_unclaimed(s, self._stale(round_id))
            excess = min(trim, self.open_pairs(s) - self.config.max_backlog)
            if excess > 0:
                fresh = (*self._unstarted(), Comparison.round_id == round_id)
                order = (Comparison.priority.asc(), Comparison.id.desc())
                dropped = self._delete_unclaimed(s, fresh, limit=excess, order=order)
                log.info(
                    "[%s] stale pairs claimed during the publish; dropped %d new pairs to keep the backlog bound",
                    self.name,
                    dropped,
                )
        return retired


def _gold_fields(clip_a: int, clip_b: int, better: int | None) -> dict[str, Any]:
    """A new comparison's gold columns: ordinary (``better`` None), or gold with the known answer."""
    if better is None:
        return {}
    if better not in (clip_a, clip_b):
        raise ValueError(f"gold answer clip {better} is not in the pair ({clip_a}, {clip_b})")
    return {"is_gold": True, "gold_answer": "clip_a" if better == clip_a else "clip_b", "needs_labels": True}
