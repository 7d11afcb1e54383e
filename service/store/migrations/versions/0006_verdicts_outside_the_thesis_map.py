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


BEFORE = {'seed_ensemble': 1, 'reward_inputs': 'state'}
"""What every study stored before this revision learned with."""
STUDIES = sa.table('studies', sa.column('id', sa.Integer), sa.column('config', sa.JSON))


def upgrade() -> None:
    # A study stored before learned R̂ on states from its seed alone: say so in its
    # configuration, which a missing key would now read as today's defaults. Its config_hash
    # stays what it was.
    bind = op.get_bind()
    for study_id, config in bind.execute(sa.select(STUDIES.c.id, STUDIES.c.config)).all():
        if isinstance(config, dict) and any(key not in config for key in BEFORE):
            bind.execute(STUDIES.update().where(STUDIES.c.id == study_id).values(config={**BEFORE, **config}))
    with op.batch_alter_table('evaluations', schema=None) as batch_op:
        # Earlier evaluations learned one seed and planned on one π̂: their interval is unknown (null).
        for column in FLOATS:
            batch_op.add_column(sa.Column(column, sa.Float(), nullable=True))
        batch_op.add_column(sa.Column('seed_alphas', sa.JSON(), nullable=True))
        # Every earlier evaluation learned a reward on states.
        batch_op.add_column(sa.Column('reward_inputs', sa.String(length=20), nullable=False, server_default='state'))


def downgrade() -> None:
    bind = op.get_bind()
    for study_id, config in bind.execute(sa.select(STUDIES.c.id, STUDIES.c.config)).all():
        if isinstance(config, dict) and all(config.get(key) == value for key, value in BEFORE.items()):
            rest = {k: v for k, v in config.items() if k not in BEFORE}
            bind.execute(STUDIES.update().where(STUDIES.c.id == study_id).values(config=rest))
    with op.batch_alter_table('evaluations', schema=None) as batch_op:
        for column in ('reward_inputs', 'seed_alphas', *reversed(FLOATS)):
            batch_op.drop_column(column)
