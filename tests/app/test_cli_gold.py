"""``preflab gold`` and ``preflab labeller quality`` on SQLite and PostgreSQL."""

from __future__ import annotations

from sqlalchemy import select

from app.assignment import next_assignments
from app.labelling import submit_label
from app.models import Comparison, Experiment
from tests.app.api_support import add_labeller, opened, seed
from tests.app.test_cli import cli_env, preflab  # noqa: F401  (cli_env is a fixture)


def test_gold_set_list_unset_and_refusals(cli_env):  # noqa: F811
    seeded = seed(cli_env, 2)
    first, second = seeded.comparison_ids
    with opened(cli_env) as db, db.read_session() as s:
        c = s.get(Comparison, first)
        a, b = c.clip_a_id, c.clip_b_id
    assert "No gold pairs in 'hopper'" in preflab("gold", "list", "-e", "hopper").output
    r = preflab("gold", "set", str(first), "-e", "hopper", "--better", str(b))
    assert r.exit_code == 0 and f"gold, clip {b} is better" in r.output, r.output
    listed = preflab("gold", "list", "-e", "hopper")
    assert listed.exit_code == 0 and f"comparison {first} " in listed.output and f"comparison {second} " not in listed.output
    for args, says in (
        (["--better", "999999"], "is not in comparison"),
        (["--better", str(a), "--equal"], "not both"),
        ([], "say which clip is better"),
    ):
        bad = preflab("gold", "set", str(second), "-e", "hopper", *args)
        assert bad.exit_code == 1 and says in bad.output, bad.output
    assert preflab("gold", "set", "999999", "-e", "hopper", "--equal").exit_code == 1
    assert "No experiment 'nope'" in preflab("gold", "set", str(first), "-e", "nope", "--equal").output
    with opened(cli_env) as db, db.read_session() as s:
        assert [(c.id, c.gold_answer) for c in s.scalars(select(Comparison).order_by(Comparison.id))] == [
            (first, "clip_b"), (second, None)]
    r = preflab("gold", "unset", str(first), "-e", "hopper")
    assert r.exit_code == 0 and "not gold" in r.output
    with opened(cli_env) as db, db.read_session() as s:
        assert s.get(Comparison, first).is_gold is False


def test_labeller_quality_prints_each_labeller_and_the_rule(cli_env):  # noqa: F811
    seeded = seed(cli_env, 2)
    assert preflab("gold", "set", str(seeded.comparison_ids[0]), "-e", "hopper", "--equal").exit_code == 0
    ann, _ = add_labeller(cli_env, "ann")
    with opened(cli_env) as db:
        for _ in range(2):
            with db.session() as s:
                exp = s.get(Experiment, seeded.experiment_id)
                (lease,) = next_assignments(s, ann, exp, 1, lease_seconds=60, gold_rate=1.0)
                submit_label(s, ann, lease.id, "equal", 1200)
    r = preflab("labeller", "quality", "-e", "hopper")
    assert r.exit_code == 0, r.output
    line = next(x for x in r.output.splitlines() if x.startswith("ann"))
    assert line.split()[:3] == ["ann", "2", "1/1"] and "1200ms" in line and "FLAGGED" not in line
    # Reliability (4 + 1) / (5 + 1) after one right gold answer; weight (2 * 5/6 - 1) / 0.6.
    assert line.split()[6:8] == ["0.83", "1.11"]
    assert "Krippendorff's alpha: - over 0 pairs" in r.output and "flagged: reliability below 0.6" in r.output
