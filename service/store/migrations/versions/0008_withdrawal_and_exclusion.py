"""withdrawal and exclusion: the audit log, why a participant or batch is excluded, and the
archived study state (a String column: no constraint to change)

Revision ID: 0008
Revises: 0007
Create Date: 2027-01-12
"""

import sqlalchemy as sa
from alembic import op

revision = '0008'
down_revision = '0007'
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table('audit_log',
    sa.Column('id', sa.Integer(), nullable=False),
    sa.Column('action', sa.String(length=20), nullable=False),
    sa.Column('study', sa.String(length=200), nullable=False),
    sa.Column('participant_hash', sa.String(length=64), nullable=True),
    sa.Column('batch_id', sa.String(length=36), nullable=True),
    sa.Column('operator', sa.String(length=200), nullable=False),
    sa.Column('reason', sa.Text(), nullable=True),
    sa.Column('removed', sa.JSON(), nullable=False),
    sa.Column('mlflow_state', sa.String(length=10), nullable=False),
    sa.Column('mlflow_pending', sa.JSON(), nullable=True),
    sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
    sa.Column('finished_at', sa.DateTime(timezone=True), nullable=True),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_audit_log'))
    )
    with op.batch_alter_table('audit_log', schema=None) as batch_op:
        batch_op.create_index(batch_op.f('ix_audit_log_study'), ['study'], unique=False)
        batch_op.create_index(batch_op.f('ix_audit_log_mlflow_state'), ['mlflow_state'], unique=False)
    for table in ('participants', 'batches'):
        with op.batch_alter_table(table, schema=None) as batch_op:
            batch_op.add_column(sa.Column('excluded_reason', sa.Text(), nullable=True))
            batch_op.add_column(sa.Column('excluded_at', sa.DateTime(timezone=True), nullable=True))


def downgrade() -> None:
    # The older code knows no archived study: it goes back to ready (and takes submits again).
    op.execute("UPDATE studies SET state = 'ready' WHERE state = 'archived'")
    for table in ('batches', 'participants'):
        with op.batch_alter_table(table, schema=None) as batch_op:
            batch_op.drop_column('excluded_at')
            batch_op.drop_column('excluded_reason')
    with op.batch_alter_table('audit_log', schema=None) as batch_op:
        batch_op.drop_index(batch_op.f('ix_audit_log_mlflow_state'))
        batch_op.drop_index(batch_op.f('ix_audit_log_study'))
    op.drop_table('audit_log')
