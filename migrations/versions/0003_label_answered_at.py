"""label.answered_at: when the labeller answered, by their browser's clock

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-19 20:00:00.000000

``label.created_at`` is when the server stored the answer; an answer kept in the browser
while it was offline (or the experiment paused) reaches the server later. The browser
now sends the time it was given, kept beside it. Labels stored before have none (null).
"""
from __future__ import annotations

from alembic import op
import sqlalchemy as sa
import app.models


revision = '0003'
down_revision = '0002'
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table('label', schema=None) as batch_op:
        batch_op.add_column(sa.Column('answered_at', app.models.UTCDateTime(timezone=True), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table('label', schema=None) as batch_op:
        batch_op.drop_column('answered_at')
