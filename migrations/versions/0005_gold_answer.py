"""comparison.gold_answer: a gold pair's known answer

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-20 01:00:00.000000

A gold pair (``is_gold``) now carries its known answer, against the pair's own clips:
``clip_a``, ``clip_b`` or ``equal`` (app/gold.py); labellers are measured against it
(app/quality.py). A pair marked gold before this revision had no known answer and was
treated like any other pair (only never retired); it can measure nothing, so it is
unmarked here, and the constraints then hold: a gold pair has an answer, and only a gold
pair has one.
"""
from __future__ import annotations

from alembic import op
import sqlalchemy as sa


revision = '0005'
down_revision = '0004'
branch_labels = None
depends_on = None

_comparison = sa.table('comparison', sa.column('is_gold', sa.Boolean()), sa.column('gold_answer', sa.String(10)))


def upgrade() -> None:
    with op.batch_alter_table('comparison', schema=None) as batch_op:
        batch_op.add_column(sa.Column('gold_answer', sa.String(length=10), nullable=True))
    op.execute(_comparison.update().where(_comparison.c.is_gold == sa.true()).values(is_gold=False))
    with op.batch_alter_table('comparison', schema=None) as batch_op:
        batch_op.create_check_constraint(
            op.f('ck_comparison_gold_answer'), "gold_answer IS NULL OR gold_answer IN ('clip_a', 'clip_b', 'equal')"
        )
        batch_op.create_check_constraint(
            op.f('ck_comparison_gold_known'),
            "(is_gold AND gold_answer IS NOT NULL) OR (NOT is_gold AND gold_answer IS NULL)",
        )


def downgrade() -> None:
    with op.batch_alter_table('comparison', schema=None) as batch_op:
        batch_op.drop_constraint(op.f('ck_comparison_gold_known'), type_='check')
        batch_op.drop_constraint(op.f('ck_comparison_gold_answer'), type_='check')
        batch_op.drop_column('gold_answer')
