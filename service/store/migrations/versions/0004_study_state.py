"""study state: preparing | ready | failed, with its reason; no solution while preparing

Revision ID: 0004
Revises: 0003
Create Date: 2027-01-05
"""

import sqlalchemy as sa
from alembic import op

revision = '0004'
down_revision = '0003'
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table('studies', schema=None) as batch_op:
        # Every existing study has its solution: it is ready.
        batch_op.add_column(sa.Column('state', sa.String(length=20), nullable=False, server_default='ready'))
        batch_op.add_column(sa.Column('state_reason', sa.Text(), nullable=True))
        batch_op.alter_column('solution_id', existing_type=sa.Integer(), nullable=True)


def downgrade() -> None:
    op.execute("DELETE FROM studies WHERE solution_id IS NULL")  # no way back for a study without a solution
    with op.batch_alter_table('studies', schema=None) as batch_op:
        batch_op.alter_column('solution_id', existing_type=sa.Integer(), nullable=False)
        batch_op.drop_column('state_reason')
        batch_op.drop_column('state')
