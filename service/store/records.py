"""An Evaluation as an evaluation row and back: the one place where the two meet.

Every figure with ``column`` (prefeval.record) is kept under its own name; the participant and
its metadata are the participant's own row, and the training curve a mapping of its fields.
Rows from before a column was added hold NULL there and read back as the field's default.
"""

from __future__ import annotations

import dataclasses
from dataclasses import MISSING
from typing import Any

from prefeval.record import Evaluation, figures
from service.store.models import EvaluationRow, Participant

CURVE = "training_curve"


def stored_figures() -> tuple[str, ...]:
    """The Evaluation fields an evaluation row keeps under the same name."""
    return tuple(f.name for f, figure in figures() if figure.column)


def row_from_evaluation(evaluation: Evaluation, **keys: Any) -> EvaluationRow:
    """The row of ``evaluation``; ``keys`` are the row's own (job, study, batch, set, ...)."""
    values = {name: getattr(evaluation, name) for name in stored_figures()}
    values[CURVE] = dataclasses.asdict(evaluation.training_curve)  # JSON, not the dataclass
    return EvaluationRow(**keys, **values)


def evaluation_from_row(row: EvaluationRow, participant: Participant) -> Evaluation:
    """The Evaluation read back from its row and its participant's."""
    from prefeval.irl import TrainingCurve  # torch: only where a row becomes an Evaluation again

    values: dict[str, Any] = {CURVE: TrainingCurve(**row.training_curve)}
    for f, figure in figures():
        if not figure.column or f.name == CURVE:
            continue
        value = getattr(row, f.name)
        if value is None and f.default_factory is not MISSING:
            value = f.default_factory()
        elif value is None and f.default is not MISSING:
            value = f.default
        values[f.name] = value
    return Evaluation(participant=participant.external_id, metadata=dict(participant.metadata_), **values)
