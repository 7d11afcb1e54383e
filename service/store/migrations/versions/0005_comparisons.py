"""comparisons: how many a set holds; the learner, comparison accuracy, ensemble disagreement
and ensemble members of an evaluation

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-16
"""

import sqlalchemy as sa
from alembic import op

revision = '0005'
down_revision = '0004'
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table('demonstration_sets', schema=None) as batch_op:
        # Every existing set holds demonstrations only.
        batch_op.add_column(sa.Column('n_comparisons', sa.Integer(), nullable=False, server_default='0'))
    with op.batch_alter_table('evaluations', schema=None) as batch_op:
        # Every existing evaluation learned from demonstrations.
        batch_op.add_column(
            sa.Column('learner', sa.String(length=20), nullable=False, server_default='demonstrations')
        )
        batch_op.add_column(sa.Column('comparison_accuracy', sa.Float(), nullable=True))
        batch_op.add_column(sa.Column('ensemble_disagreement', sa.Float(), nullable=True))
        batch_op.add_column(sa.Column('member_rewards', sa.LargeBinary(), nullable=True))


def downgrade() -> None:
    # The older schema cannot hold a set's comparisons (its workers would read such a set as
    # demonstrations only): those sets go, with their jobs and evaluations.
    with_comparisons = "SELECT id FROM demonstration_sets WHERE n_comparisons > 0"
    for table in ('evaluations', 'jobs'):
        op.execute(f"DELETE FROM {table} WHERE demonstration_set_id IN ({with_comparisons})")
    op.execute("DELETE FROM demonstration_sets WHERE n_comparisons > 0")
    with op.batch_alter_table('evaluations', schema=None) as batch_op:
        for column in ('member_rewards', 'ensemble_disagreement', 'comparison_accuracy', 'learner'):
            batch_op.drop_column(column)
    with op.batch_alter_table('demonstration_sets', schema=None) as batch_op:
        batch_op.drop_column('n_comparisons')
