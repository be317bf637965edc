"""an index on clip.video_path

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-19 20:10:00.000000

``/media/<path>`` looks a clip up by its path, to hide the clips of paused and finished
experiments from labellers; every clip request does, so the lookup is indexed.
"""
from __future__ import annotations

from alembic import op


revision = '0004'
down_revision = '0003'
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table('clip', schema=None) as batch_op:
        batch_op.create_index(batch_op.f('ix_clip_video_path'), ['video_path'], unique=False)


def downgrade() -> None:
    with op.batch_alter_table('clip', schema=None) as batch_op:
        batch_op.drop_index(batch_op.f('ix_clip_video_path'))
