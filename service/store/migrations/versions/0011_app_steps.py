"""app steps: the episode a participation session is playing where the server takes each step

Revision ID: 0011
Revises: 0010
Create Date: 2027-01-25
"""

import sqlalchemy as sa
from alembic import op

revision = '0011'
down_revision = '0010'
branch_labels = None
depends_on = None


def upgrade() -> None:
    # Sessions from before play deterministic worlds on the page: none has an episode here.
    with op.batch_alter_table('participation_sessions', schema=None) as batch_op:
        batch_op.add_column(sa.Column('playing', sa.JSON(), nullable=True))


def downgrade() -> None:
    # An episode in progress goes with the column (the page starts it again); finished ones stay.
    with op.batch_alter_table('participation_sessions', schema=None) as batch_op:
        batch_op.drop_column('playing')
