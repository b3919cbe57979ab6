"""A visit's live state as a lease, and its stream's joints kept for a reopened room (#17).

The stored states are waiting, processing, ready and closed; connected and recording are
now the lease (live, live_until), so a visit no code left in either goes back to waiting.

Revision ID: 0004
Revises: 0003
"""

import sqlalchemy as sa
from alembic import op

revision = '0004'
down_revision = '0003'
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table('visits', schema=None) as batch_op:
        batch_op.add_column(sa.Column('live', sa.String(length=16), nullable=True))
        batch_op.add_column(sa.Column('live_until', sa.DateTime(timezone=True), nullable=True))
        batch_op.add_column(sa.Column('stream', sa.JSON(), nullable=True))
    op.execute("UPDATE visits SET state = 'waiting' WHERE state IN ('connected', 'recording')")


def downgrade() -> None:
    with op.batch_alter_table('visits', schema=None) as batch_op:
        batch_op.drop_column('stream')
        batch_op.drop_column('live_until')
        batch_op.drop_column('live')
