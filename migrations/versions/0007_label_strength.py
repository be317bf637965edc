"""label.strength: how much better, where the experiment asks

Revision ID: 0007_label_strength
Revises: 0006_studies
Create Date: 2026-12-20 04:02:06.159474

An experiment may ask how much better (its ``preference_strength`` setting): a left or
right answer then carries ``much`` or ``slightly`` (app/contract/choices.py; slightly is
a soft target for the reward model). Null: not said, and every label stored before.
Only left and right answers may have one.

On SQLite the column and its check are added with one ``ALTER TABLE ... ADD COLUMN``:
a batch copy of the table would drop ``label``'s AUTOINCREMENT and restart its id
sequence at the largest id left, so the id of an undone label could come back.
"""
from __future__ import annotations

from alembic import op
import sqlalchemy as sa


revision = '0007_label_strength'
down_revision = '0006_studies'
branch_labels = None
depends_on = None

CHECK = "strength IS NULL OR (strength IN ('much', 'slightly') AND choice IN ('left', 'right'))"


def upgrade() -> None:
    if op.get_bind().dialect.name == 'sqlite':
        op.execute(f"ALTER TABLE label ADD COLUMN strength VARCHAR(10) CONSTRAINT ck_label_strength CHECK ({CHECK})")
        return
    op.add_column('label', sa.Column('strength', sa.String(length=10), nullable=True))
    op.create_check_constraint(op.f('ck_label_strength'), 'label', CHECK)


def downgrade() -> None:
    if op.get_bind().dialect.name == 'sqlite':
        op.execute("ALTER TABLE label DROP COLUMN strength")  # its check goes with it
        return
    op.drop_constraint(op.f('ck_label_strength'), 'label', type_='check')
    op.drop_column('label', 'strength')
