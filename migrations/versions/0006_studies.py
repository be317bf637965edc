"""study links

Revision ID: 0006_studies
Revises: 0005
Create Date: 2026-12-20 01:06:31.911442

``study``: a link an operator posts on a study platform (``/s/<slug>``), with its
instructions, consent text, per-participant quota and completion code or redirect.
``participant``: who came through it (their platform id), their own labeller, and when
they consented and completed (app/studies/).
"""
from __future__ import annotations

from alembic import op
import sqlalchemy as sa
import app.models


revision = '0006_studies'
down_revision = '0005'
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table('study',
    sa.Column('id', sa.Integer(), nullable=False),
    sa.Column('experiment_id', sa.Integer(), nullable=False),
    sa.Column('slug', sa.String(length=64), nullable=False),
    sa.Column('instructions', sa.Text(), nullable=False),
    sa.Column('consent', sa.Text(), nullable=False),
    sa.Column('quota', sa.Integer(), nullable=False),
    sa.Column('completion_code', sa.String(length=100), nullable=True),
    sa.Column('completion_url', sa.String(length=2000), nullable=True),
    sa.Column('participant_param', sa.String(length=64), nullable=False),
    sa.Column('study_param', sa.String(length=64), nullable=True),
    sa.Column('session_param', sa.String(length=64), nullable=True),
    sa.Column('status', sa.String(length=20), nullable=False),
    sa.Column('created_at', app.models.UTCDateTime(timezone=True), nullable=False),
    sa.Column('closed_at', app.models.UTCDateTime(timezone=True), nullable=True),
    sa.CheckConstraint("status IN ('open', 'closed')", name=op.f('ck_study_status')),
    sa.CheckConstraint('quota >= 1', name=op.f('ck_study_quota')),
    sa.ForeignKeyConstraint(['experiment_id'], ['experiment.id'], name=op.f('fk_study_experiment_id_experiment'), ondelete='CASCADE'),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_study')),
    sa.UniqueConstraint('slug', name=op.f('uq_study_slug'))
    )
    with op.batch_alter_table('study', schema=None) as batch_op:
        batch_op.create_index(batch_op.f('ix_study_experiment_id'), ['experiment_id'], unique=False)

    op.create_table('participant',
    sa.Column('id', sa.Integer(), nullable=False),
    sa.Column('study_id', sa.Integer(), nullable=False),
    sa.Column('labeller_id', sa.Integer(), nullable=False),
    sa.Column('external_id', sa.String(length=64), nullable=False),
    sa.Column('external_study_id', sa.String(length=64), nullable=True),
    sa.Column('external_session_id', sa.String(length=64), nullable=True),
    sa.Column('created_at', app.models.UTCDateTime(timezone=True), nullable=False),
    sa.Column('consented_at', app.models.UTCDateTime(timezone=True), nullable=True),
    sa.Column('completed_at', app.models.UTCDateTime(timezone=True), nullable=True),
    sa.ForeignKeyConstraint(['labeller_id'], ['labeller.id'], name=op.f('fk_participant_labeller_id_labeller'), ondelete='CASCADE'),
    sa.ForeignKeyConstraint(['study_id'], ['study.id'], name=op.f('fk_participant_study_id_study'), ondelete='CASCADE'),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_participant')),
    sa.UniqueConstraint('labeller_id', name=op.f('uq_participant_labeller_id')),
    sa.UniqueConstraint('study_id', 'external_id', name=op.f('uq_participant_study_id_external_id'))
    )


def downgrade() -> None:
    op.drop_table('participant')
    with op.batch_alter_table('study', schema=None) as batch_op:
        batch_op.drop_index(batch_op.f('ix_study_experiment_id'))

    op.drop_table('study')
