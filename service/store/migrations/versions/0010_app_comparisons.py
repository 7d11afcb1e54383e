"""app comparisons: a participation session's comparison questions and answers

Revision ID: 0010
Revises: 0009
Create Date: 2027-01-24
"""

import sqlalchemy as sa
from alembic import op

revision = '0010'
down_revision = '0009'
branch_labels = None
depends_on = None


def upgrade() -> None:
    # Sessions from before have no questions: an empty list each.
    with op.batch_alter_table('participation_sessions', schema=None) as batch_op:
        batch_op.add_column(sa.Column('comparisons', sa.JSON(), server_default='[]', nullable=False))


def downgrade() -> None:
    # A session's answers go with the column; sets already submitted keep theirs.
    with op.batch_alter_table('participation_sessions', schema=None) as batch_op:
        batch_op.drop_column('comparisons')
