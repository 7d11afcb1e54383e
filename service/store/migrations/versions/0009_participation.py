"""participation: the study app's sessions and invites, and the study's participation section

Revision ID: 0009
Revises: 0008
Create Date: 2027-01-20
"""

import sqlalchemy as sa
from alembic import op

revision = '0009'
down_revision = '0008'
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table('studies', schema=None) as batch_op:
        batch_op.add_column(sa.Column('participation', sa.JSON(), nullable=True))
    op.create_table('invites',
    sa.Column('id', sa.Integer(), nullable=False),
    sa.Column('study_id', sa.Integer(), nullable=False),
    sa.Column('secret_hash', sa.String(length=64), nullable=False),
    sa.Column('label', sa.String(length=200), nullable=False),
    sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
    sa.Column('used_at', sa.DateTime(timezone=True), nullable=True),
    sa.ForeignKeyConstraint(['study_id'], ['studies.id'], name=op.f('fk_invites_study_id_studies'), ondelete='CASCADE'),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_invites')),
    sa.UniqueConstraint('secret_hash', name=op.f('uq_invites_secret_hash'))
    )
    with op.batch_alter_table('invites', schema=None) as batch_op:
        batch_op.create_index(batch_op.f('ix_invites_study_id'), ['study_id'], unique=False)
    op.create_table('participation_sessions',
    sa.Column('id', sa.Integer(), nullable=False),
    sa.Column('study_id', sa.Integer(), nullable=False),
    sa.Column('secret_hash', sa.String(length=64), nullable=False),
    sa.Column('external_id', sa.String(length=200), nullable=False),
    sa.Column('invite_id', sa.Integer(), nullable=True),
    sa.Column('condition', sa.String(length=200), nullable=True),
    sa.Column('stage', sa.String(length=20), nullable=False),
    sa.Column('episodes', sa.JSON(), nullable=False),
    sa.Column('batch_id', sa.String(length=36), nullable=True),
    sa.Column('completion_code', sa.String(length=32), nullable=False),
    sa.Column('abandoned', sa.Boolean(), server_default='0', nullable=False),
    sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
    sa.Column('updated_at', sa.DateTime(timezone=True), nullable=False),
    sa.Column('expires_at', sa.DateTime(timezone=True), nullable=False),
    sa.Column('finished_at', sa.DateTime(timezone=True), nullable=True),
    sa.ForeignKeyConstraint(['invite_id'], ['invites.id'], name=op.f('fk_participation_sessions_invite_id_invites'), ondelete='CASCADE'),
    sa.ForeignKeyConstraint(['study_id'], ['studies.id'], name=op.f('fk_participation_sessions_study_id_studies'), ondelete='CASCADE'),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_participation_sessions')),
    sa.UniqueConstraint('invite_id', name=op.f('uq_participation_sessions_invite_id')),
    sa.UniqueConstraint('secret_hash', name=op.f('uq_participation_sessions_secret_hash')),
    sa.UniqueConstraint('study_id', 'external_id', name=op.f('uq_participation_sessions_study_id_external_id'))
    )
    with op.batch_alter_table('participation_sessions', schema=None) as batch_op:
        batch_op.create_index(batch_op.f('ix_participation_sessions_study_id'), ['study_id'], unique=False)


def downgrade() -> None:
    # The sessions' posted episodes go with the tables: sets already submitted stay as sets.
    with op.batch_alter_table('participation_sessions', schema=None) as batch_op:
        batch_op.drop_index(batch_op.f('ix_participation_sessions_study_id'))
    op.drop_table('participation_sessions')
    with op.batch_alter_table('invites', schema=None) as batch_op:
        batch_op.drop_index(batch_op.f('ix_invites_study_id'))
    op.drop_table('invites')
    with op.batch_alter_table('studies', schema=None) as batch_op:
        batch_op.drop_column('participation')
