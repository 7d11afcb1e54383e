"""resolved sets: each demonstration set's state and action indices, as the submit's check
resolved them, beside its JSON, with the key of the world they were resolved for

Revision ID: 0007
Revises: 0006
Create Date: 2026-12-24
"""

import sqlalchemy as sa
from alembic import op

revision = '0007'
down_revision = '0006'
branch_labels = None
depends_on = None


def upgrade() -> None:
    # No backfill: resolving needs each study's world built (the science core, torch, minutes
    # for a large one) inside a migration that must stay what it is while that code changes.
    # A set stored before has no form (null) and is resolved from its JSON where it is read;
    # the worker keeps the form it made, and a submit of the same set again stores it.
    with op.batch_alter_table('demonstration_sets', schema=None) as batch_op:
        batch_op.add_column(sa.Column('resolved', sa.LargeBinary(), nullable=True))
        batch_op.add_column(sa.Column('resolved_for', sa.String(length=64), nullable=True))


def downgrade() -> None:
    # The JSON stays, and the older code resolves it where it is read.
    with op.batch_alter_table('demonstration_sets', schema=None) as batch_op:
        batch_op.drop_column('resolved_for')
        batch_op.drop_column('resolved')
