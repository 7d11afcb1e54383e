"""verdict reasons, optimality gap, tie analysis, partial-observability ranges

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-16
"""

import sqlalchemy as sa
from alembic import op

revision = '0003'
down_revision = '0002'
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table('evaluations', schema=None) as batch_op:
        batch_op.add_column(sa.Column('verdict_reason', sa.Text(), nullable=True))
        batch_op.add_column(sa.Column('horizon', sa.Integer(), nullable=True))
        batch_op.add_column(sa.Column('optimality_gap', sa.Float(), nullable=True))
        batch_op.add_column(sa.Column('tie_preferences', sa.JSON(), nullable=True))
        batch_op.add_column(sa.Column('new_ties', sa.JSON(), nullable=True))
        batch_op.add_column(sa.Column('alpha_range', sa.JSON(), nullable=True))
        batch_op.add_column(sa.Column('beta_range', sa.JSON(), nullable=True))
        batch_op.add_column(sa.Column('robust_verdict', sa.String(length=20), nullable=True))
    with op.batch_alter_table('solutions', schema=None) as batch_op:
        batch_op.add_column(sa.Column('optimality_gap', sa.Float(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table('solutions', schema=None) as batch_op:
        batch_op.drop_column('optimality_gap')
    with op.batch_alter_table('evaluations', schema=None) as batch_op:
        for column in ('robust_verdict', 'beta_range', 'alpha_range', 'new_ties', 'tie_preferences',
                       'optimality_gap', 'horizon', 'verdict_reason'):
            batch_op.drop_column(column)
