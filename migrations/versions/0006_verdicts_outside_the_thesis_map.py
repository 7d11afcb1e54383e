"""verdicts outside the thesis map: α's interval over R̂'s optimal policies and the seeds,
the relative α, π̂'s completion, the learned reward's inputs

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-21
"""

import sqlalchemy as sa
from alembic import op

revision = '0006'
down_revision = '0005'
branch_labels = None
depends_on = None

FLOATS = ('alpha_min', 'alpha_max', 'relative_alpha', 'learned_completion', 'required_completion')


def upgrade() -> None:
    with op.batch_alter_table('evaluations', schema=None) as batch_op:
        # Earlier evaluations learned one seed and planned on one π̂: their interval is unknown (null).
        for column in FLOATS:
            batch_op.add_column(sa.Column(column, sa.Float(), nullable=True))
        batch_op.add_column(sa.Column('seed_alphas', sa.JSON(), nullable=True))
        # Every earlier evaluation learned a reward on states.
        batch_op.add_column(sa.Column('reward_inputs', sa.String(length=20), nullable=False, server_default='state'))


def downgrade() -> None:
    with op.batch_alter_table('evaluations', schema=None) as batch_op:
        for column in ('reward_inputs', 'seed_alphas', *reversed(FLOATS)):
            batch_op.drop_column(column)
