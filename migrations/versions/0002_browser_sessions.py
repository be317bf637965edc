"""browser sessions and token issue times

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-19 19:00:00.000000

``browser_session``: server-side sessions the cookie points to (app/websession.py).
``labeller.token_issued_at``: when the current token was issued, for its expiry; tokens
that exist at upgrade count as issued at the upgrade.
"""
from __future__ import annotations

import datetime as dt

from alembic import op
import sqlalchemy as sa
import app.models


revision = '0002'
down_revision = '0001'
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table('browser_session',
    sa.Column('id', sa.Integer(), nullable=False),
    sa.Column('id_hash', sa.String(length=64), nullable=False),
    sa.Column('labeller_id', sa.Integer(), nullable=False),
    sa.Column('csrf', sa.String(length=64), nullable=False),
    sa.Column('created_at', app.models.UTCDateTime(timezone=True), nullable=False),
    sa.Column('last_seen_at', app.models.UTCDateTime(timezone=True), nullable=False),
    sa.Column('expires_at', app.models.UTCDateTime(timezone=True), nullable=False),
    sa.ForeignKeyConstraint(['labeller_id'], ['labeller.id'], name=op.f('fk_browser_session_labeller_id_labeller'), ondelete='CASCADE'),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_browser_session')),
    sa.UniqueConstraint('id_hash', name=op.f('uq_browser_session_id_hash'))
    )
    with op.batch_alter_table('browser_session', schema=None) as batch_op:
        batch_op.create_index(batch_op.f('ix_browser_session_labeller_id'), ['labeller_id'], unique=False)

    # Added nullable, filled, then made NOT NULL (SQLite: a table rebuild in batch mode).
    with op.batch_alter_table('labeller', schema=None) as batch_op:
        batch_op.add_column(sa.Column('token_issued_at', app.models.UTCDateTime(timezone=True), nullable=True))
    labeller = sa.table('labeller', sa.column('token_issued_at', app.models.UTCDateTime(timezone=True)))
    op.execute(labeller.update().values(token_issued_at=dt.datetime.now(dt.timezone.utc)))
    with op.batch_alter_table('labeller', schema=None) as batch_op:
        batch_op.alter_column('token_issued_at', existing_type=app.models.UTCDateTime(timezone=True), nullable=False)


def downgrade() -> None:
    with op.batch_alter_table('labeller', schema=None) as batch_op:
        batch_op.drop_column('token_issued_at')

    with op.batch_alter_table('browser_session', schema=None) as batch_op:
        batch_op.drop_index(batch_op.f('ix_browser_session_labeller_id'))

    op.drop_table('browser_session')
