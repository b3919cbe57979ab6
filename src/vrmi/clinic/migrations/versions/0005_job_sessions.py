"""A job's session file is a recording of kind "session": "recording" is the page's blob of
poses, which a job now stores beside it (with the model, texture and key frames), so the
doctor's page can play a processed upload.

Revision ID: 0005
Revises: 0004
"""

from alembic import op

revision = '0005'
down_revision = '0004'
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.execute("UPDATE recordings SET kind = 'session' WHERE source = 'job' AND kind = 'recording'")


def downgrade() -> None:
    op.execute("UPDATE recordings SET kind = 'recording' WHERE source = 'job' AND kind = 'session'")
