"""One record of an evaluation: the figures declared on Evaluation (prefeval.record) are in every
place they should be, the row's columns and the API's fields, with types that fit."""

from __future__ import annotations

import types
import typing
from dataclasses import MISSING
from typing import Any

import numpy as np
import pytest
from sqlalchemy import JSON, Boolean, Float, Integer, String

from prefeval.record import field_types, figures
from service.api.documents import EvaluationFigures, JobEvaluation
from service.read.queries import EVALUATION_FIGURES, TIE_ANALYSIS
from service.store.models import EvaluationRow, NumpyArray
from service.tracking import SCALAR_METRICS, TAG_FIGURES

ROW_ONLY = {
    "id", "job_id", "study_id", "batch_id", "participant_id", "demonstration_set_id", "config_hash",
    "mlflow_run_id", "in_mlflow", "logged_at", "created_at",
}
"""The row's own columns: where the evaluation is, not what it found."""
COLUMN_TYPES = {float: Float, int: Integer, bool: Boolean, str: String, list: JSON, dict: JSON, np.ndarray: NumpyArray}
COLUMNS = EvaluationRow.__table__.columns
TYPES = field_types()
DECLARED = {f.name: (f, figure) for f, figure in figures()}


def admits_none(kind: Any) -> bool:
    return isinstance(kind, types.UnionType) and type(None) in typing.get_args(kind)


def base(kind: Any) -> Any:
    """float | None -> float, list[float] -> list."""
    if isinstance(kind, types.UnionType):
        (kind,) = [k for k in typing.get_args(kind) if k is not type(None)]
    return typing.get_origin(kind) or kind


STORED = [name for name, (_, figure) in DECLARED.items() if figure.column]
API = [name for name, (_, figure) in DECLARED.items() if figure.api]


@pytest.mark.parametrize("name", STORED)
def test_each_stored_figure_has_its_column(name):
    f, _ = DECLARED[name]
    assert name in COLUMNS, f"{name}: declared column=True on Evaluation, no EvaluationRow column"
    column, kind = COLUMNS[name], TYPES[name]
    if name == "training_curve":  # kept as a mapping of its fields
        assert isinstance(column.type, JSON)
        return
    assert isinstance(column.type, COLUMN_TYPES[base(kind)]), f"{name}: {kind} in a {column.type!r} column"
    if admits_none(kind):
        assert column.nullable, f"{name}: the field may be None, its column is NOT NULL"
    if column.nullable and not admits_none(kind):  # a NULL from before the column's migration reads as the default
        assert f.default is not MISSING or f.default_factory is not MISSING, (
            f"{name}: a nullable column for a field that is never None and has no default"
        )


def test_each_column_is_a_figure_or_the_rows_own():
    figures_kept = set(STORED)
    strays = sorted(set(COLUMNS.keys()) - figures_kept - ROW_ONLY)
    assert not strays, f"EvaluationRow columns with no Evaluation field declared column=True: {strays}"


@pytest.mark.parametrize("name", API)
def test_each_api_figure_is_in_evaluation_figures_as_its_column_serves_it(name):
    assert name in EvaluationFigures.model_fields, f"{name}: declared api=True, not in EvaluationFigures"
    field = EvaluationFigures.model_fields[name]
    if COLUMNS[name].nullable:
        assert admits_none(field.annotation) and field.default is None, name


def test_the_api_has_no_field_that_is_neither_a_figure_nor_the_rows():
    strays = sorted(set(EvaluationFigures.model_fields) - set(API) - ROW_ONLY)
    assert not strays, strays
    assert all(name in COLUMNS for name in EvaluationFigures.model_fields)  # the read model reads them from the row


def test_the_documents_carry_the_read_models_figures_in_its_order():
    """The read model takes its columns from prefeval.record, not from the API; the documents
    follow it."""
    assert tuple(EvaluationFigures.model_fields) == EVALUATION_FIGURES
    assert tuple(JobEvaluation.model_fields) == (*EVALUATION_FIGURES, *TIE_ANALYSIS)


def test_mlflow_figures_are_numbers_or_text():
    for name, (_, figure) in DECLARED.items():
        if figure.mlflow == "metric":
            assert base(TYPES[name]) in (int, float), name
        elif figure.mlflow in ("range", "count"):
            assert base(TYPES[name]) is list, name
        elif figure.mlflow == "tag":
            assert base(TYPES[name]) in (str, bool), name
    assert SCALAR_METRICS[:2] == ("alpha", "beta") and "verdict" in TAG_FIGURES
