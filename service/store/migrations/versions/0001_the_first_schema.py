"""the first schema

Revision ID: 0001
Revises:
Create Date: 2026-12-13
"""

import sqlalchemy as sa
from alembic import op

revision = '0001'
down_revision = None
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table('environments',
    sa.Column('id', sa.Integer(), nullable=False),
    sa.Column('spec_hash', sa.String(length=64), nullable=False),
    sa.Column('name', sa.String(length=200), nullable=False),
    sa.Column('kind', sa.String(length=40), nullable=False),
    sa.Column('spec', sa.JSON(), nullable=False),
    sa.Column('n_states', sa.Integer(), nullable=False),
    sa.Column('n_actions', sa.Integer(), nullable=False),
    sa.Column('horizon', sa.Integer(), nullable=True),
    sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_environments')),
    sa.UniqueConstraint('spec_hash', name=op.f('uq_environments_spec_hash'))
    )
    op.create_table('solutions',
    sa.Column('id', sa.Integer(), nullable=False),
    sa.Column('environment_id', sa.Integer(), nullable=False),
    sa.Column('solver_hash', sa.String(length=64), nullable=False),
    sa.Column('solver', sa.JSON(), nullable=False),
    sa.Column('optimal_return', sa.Float(), nullable=False),
    sa.Column('least_ideal_return', sa.Float(), nullable=False),
    sa.Column('worst_return', sa.Float(), nullable=False),
    sa.Column('completion_probability', sa.Float(), nullable=False),
    sa.Column('has_ties', sa.Boolean(), nullable=False),
    sa.Column('ties', sa.JSON(), nullable=False),
    sa.Column('optimal_policy', sa.LargeBinary(), nullable=False),
    sa.Column('least_ideal_policy', sa.LargeBinary(), nullable=False),
    sa.Column('arrays', sa.LargeBinary(), nullable=False),
    sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
    sa.ForeignKeyConstraint(['environment_id'], ['environments.id'], name=op.f('fk_solutions_environment_id_environments'), ondelete='CASCADE'),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_solutions')),
    sa.UniqueConstraint('environment_id', 'solver_hash', name=op.f('uq_solutions_environment_id_solver_hash'))
    )
    op.create_table('studies',
    sa.Column('id', sa.Integer(), nullable=False),
    sa.Column('name', sa.String(length=200), nullable=False),
    sa.Column('description', sa.Text(), nullable=True),
    sa.Column('environment_id', sa.Integer(), nullable=False),
    sa.Column('solution_id', sa.Integer(), nullable=False),
    sa.Column('reward_observability', sa.String(length=20), nullable=False),
    sa.Column('beta', sa.Float(), nullable=True),
    sa.Column('score', sa.String(length=20), nullable=False),
    sa.Column('config', sa.JSON(), nullable=False),
    sa.Column('config_hash', sa.String(length=64), nullable=False),
    sa.Column('mlflow_experiment_id', sa.String(length=64), nullable=True),
    sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
    sa.ForeignKeyConstraint(['environment_id'], ['environments.id'], name=op.f('fk_studies_environment_id_environments')),
    sa.ForeignKeyConstraint(['solution_id'], ['solutions.id'], name=op.f('fk_studies_solution_id_solutions')),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_studies')),
    sa.UniqueConstraint('name', name=op.f('uq_studies_name'))
    )
    op.create_table('batches',
    sa.Column('id', sa.String(length=36), nullable=False),
    sa.Column('study_id', sa.Integer(), nullable=False),
    sa.Column('content_hash', sa.String(length=64), nullable=False),
    sa.Column('n_sets', sa.Integer(), nullable=False),
    sa.Column('source', sa.String(length=500), nullable=True),
    sa.Column('mlflow_run_id', sa.String(length=64), nullable=True),
    sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
    sa.ForeignKeyConstraint(['study_id'], ['studies.id'], name=op.f('fk_batches_study_id_studies'), ondelete='CASCADE'),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_batches')),
    sa.UniqueConstraint('study_id', 'content_hash', name=op.f('uq_batches_study_id_content_hash'))
    )
    with op.batch_alter_table('batches', schema=None) as batch_op:
        batch_op.create_index(batch_op.f('ix_batches_study_id'), ['study_id'], unique=False)

    op.create_table('participants',
    sa.Column('id', sa.Integer(), nullable=False),
    sa.Column('study_id', sa.Integer(), nullable=False),
    sa.Column('external_id', sa.String(length=200), nullable=False),
    sa.Column('metadata', sa.JSON(), nullable=False),
    sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
    sa.ForeignKeyConstraint(['study_id'], ['studies.id'], name=op.f('fk_participants_study_id_studies'), ondelete='CASCADE'),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_participants')),
    sa.UniqueConstraint('study_id', 'external_id', name=op.f('uq_participants_study_id_external_id'))
    )
    op.create_table('demonstration_sets',
    sa.Column('id', sa.Integer(), nullable=False),
    sa.Column('study_id', sa.Integer(), nullable=False),
    sa.Column('participant_id', sa.Integer(), nullable=False),
    sa.Column('content_hash', sa.String(length=64), nullable=False),
    sa.Column('content', sa.JSON(), nullable=False),
    sa.Column('n_trajectories', sa.Integer(), nullable=False),
    sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
    sa.ForeignKeyConstraint(['participant_id'], ['participants.id'], name=op.f('fk_demonstration_sets_participant_id_participants'), ondelete='CASCADE'),
    sa.ForeignKeyConstraint(['study_id'], ['studies.id'], name=op.f('fk_demonstration_sets_study_id_studies'), ondelete='CASCADE'),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_demonstration_sets')),
    sa.UniqueConstraint('study_id', 'content_hash', name=op.f('uq_demonstration_sets_study_id_content_hash'))
    )
    with op.batch_alter_table('demonstration_sets', schema=None) as batch_op:
        batch_op.create_index(batch_op.f('ix_demonstration_sets_participant_id'), ['participant_id'], unique=False)

    op.create_table('jobs',
    sa.Column('id', sa.Integer(), nullable=False),
    sa.Column('study_id', sa.Integer(), nullable=False),
    sa.Column('batch_id', sa.String(length=36), nullable=False),
    sa.Column('demonstration_set_id', sa.Integer(), nullable=False),
    sa.Column('config_hash', sa.String(length=64), nullable=False),
    sa.Column('state', sa.String(length=20), nullable=False),
    sa.Column('attempts', sa.Integer(), nullable=False),
    sa.Column('lease_token', sa.String(length=36), nullable=True),
    sa.Column('lease_expires_at', sa.DateTime(timezone=True), nullable=True),
    sa.Column('worker', sa.String(length=200), nullable=True),
    sa.Column('progress', sa.Float(), nullable=False),
    sa.Column('error', sa.Text(), nullable=True),
    sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
    sa.Column('published_at', sa.DateTime(timezone=True), nullable=True),
    sa.Column('started_at', sa.DateTime(timezone=True), nullable=True),
    sa.Column('finished_at', sa.DateTime(timezone=True), nullable=True),
    sa.Column('updated_at', sa.DateTime(timezone=True), nullable=False),
    sa.ForeignKeyConstraint(['batch_id'], ['batches.id'], name=op.f('fk_jobs_batch_id_batches'), ondelete='CASCADE'),
    sa.ForeignKeyConstraint(['demonstration_set_id'], ['demonstration_sets.id'], name=op.f('fk_jobs_demonstration_set_id_demonstration_sets'), ondelete='CASCADE'),
    sa.ForeignKeyConstraint(['study_id'], ['studies.id'], name=op.f('fk_jobs_study_id_studies'), ondelete='CASCADE'),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_jobs')),
    sa.UniqueConstraint('demonstration_set_id', 'config_hash', name=op.f('uq_jobs_demonstration_set_id_config_hash'))
    )
    with op.batch_alter_table('jobs', schema=None) as batch_op:
        batch_op.create_index(batch_op.f('ix_jobs_batch_id'), ['batch_id'], unique=False)
        batch_op.create_index('ix_jobs_study_state', ['study_id', 'state'], unique=False)

    op.create_table('evaluations',
    sa.Column('id', sa.Integer(), nullable=False),
    sa.Column('job_id', sa.Integer(), nullable=False),
    sa.Column('study_id', sa.Integer(), nullable=False),
    sa.Column('batch_id', sa.String(length=36), nullable=False),
    sa.Column('participant_id', sa.Integer(), nullable=False),
    sa.Column('demonstration_set_id', sa.Integer(), nullable=False),
    sa.Column('config_hash', sa.String(length=64), nullable=False),
    sa.Column('optimal_return', sa.Float(), nullable=False),
    sa.Column('least_ideal_return', sa.Float(), nullable=False),
    sa.Column('beta', sa.Float(), nullable=False),
    sa.Column('learned_return', sa.Float(), nullable=False),
    sa.Column('alpha', sa.Float(), nullable=False),
    sa.Column('verdict', sa.String(length=20), nullable=False),
    sa.Column('preference_case', sa.String(length=20), nullable=False),
    sa.Column('score', sa.String(length=20), nullable=False),
    sa.Column('has_ties', sa.Boolean(), nullable=False),
    sa.Column('ties', sa.JSON(), nullable=False),
    sa.Column('demonstrations_optimal', sa.Boolean(), nullable=False),
    sa.Column('demonstration_returns', sa.JSON(), nullable=False),
    sa.Column('evd', sa.Float(), nullable=False),
    sa.Column('learned_reward', sa.LargeBinary(), nullable=False),
    sa.Column('learned_policy', sa.LargeBinary(), nullable=False),
    sa.Column('training_curve', sa.JSON(), nullable=False),
    sa.Column('iterations', sa.Integer(), nullable=False),
    sa.Column('converged', sa.Boolean(), nullable=False),
    sa.Column('optimal_actions', sa.JSON(), nullable=True),
    sa.Column('learned_actions', sa.JSON(), nullable=True),
    sa.Column('mlflow_run_id', sa.String(length=64), nullable=True),
    sa.Column('in_mlflow', sa.Boolean(), nullable=False),
    sa.Column('logged_at', sa.DateTime(timezone=True), nullable=True),
    sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
    sa.ForeignKeyConstraint(['batch_id'], ['batches.id'], name=op.f('fk_evaluations_batch_id_batches'), ondelete='CASCADE'),
    sa.ForeignKeyConstraint(['demonstration_set_id'], ['demonstration_sets.id'], name=op.f('fk_evaluations_demonstration_set_id_demonstration_sets'), ondelete='CASCADE'),
    sa.ForeignKeyConstraint(['job_id'], ['jobs.id'], name=op.f('fk_evaluations_job_id_jobs'), ondelete='CASCADE'),
    sa.ForeignKeyConstraint(['participant_id'], ['participants.id'], name=op.f('fk_evaluations_participant_id_participants'), ondelete='CASCADE'),
    sa.ForeignKeyConstraint(['study_id'], ['studies.id'], name=op.f('fk_evaluations_study_id_studies'), ondelete='CASCADE'),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_evaluations')),
    sa.UniqueConstraint('demonstration_set_id', 'config_hash', name=op.f('uq_evaluations_demonstration_set_id_config_hash')),
    sa.UniqueConstraint('job_id', name=op.f('uq_evaluations_job_id'))
    )
    with op.batch_alter_table('evaluations', schema=None) as batch_op:
        batch_op.create_index(batch_op.f('ix_evaluations_batch_id'), ['batch_id'], unique=False)
        batch_op.create_index(batch_op.f('ix_evaluations_in_mlflow'), ['in_mlflow'], unique=False)
        batch_op.create_index(batch_op.f('ix_evaluations_study_id'), ['study_id'], unique=False)



def downgrade() -> None:
    with op.batch_alter_table('evaluations', schema=None) as batch_op:
        batch_op.drop_index(batch_op.f('ix_evaluations_study_id'))
        batch_op.drop_index(batch_op.f('ix_evaluations_in_mlflow'))
        batch_op.drop_index(batch_op.f('ix_evaluations_batch_id'))

    op.drop_table('evaluations')
    with op.batch_alter_table('jobs', schema=None) as batch_op:
        batch_op.drop_index('ix_jobs_study_state')
        batch_op.drop_index(batch_op.f('ix_jobs_batch_id'))

    op.drop_table('jobs')
    with op.batch_alter_table('demonstration_sets', schema=None) as batch_op:
        batch_op.drop_index(batch_op.f('ix_demonstration_sets_participant_id'))

    op.drop_table('demonstration_sets')
    op.drop_table('participants')
    with op.batch_alter_table('batches', schema=None) as batch_op:
        batch_op.drop_index(batch_op.f('ix_batches_study_id'))

    op.drop_table('batches')
    op.drop_table('studies')
    op.drop_table('solutions')
    op.drop_table('environments')
