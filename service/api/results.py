"""A study's results (paged, filtered, JSON or CSV) and its summary (read tokens)."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Depends, Query, Request
from fastapi.responses import PlainTextResponse

from service.api.common import ERRORS, MAX_ID, HTTPFailure, allow, db_of, principal
from service.api.documents import ReportDocument, ResultsPage, SummaryDocument, Verdict
from service.read.queries import results_page
from service.read.reports import results_csv, study_report, study_summary
from service.tokens import Principal

router = APIRouter(tags=["results"])


@router.get(
    "/studies/{name}/results",
    response_model=ResultsPage,
    responses={
        **ERRORS,
        200: {
            "content": {"text/csv": {"schema": {"type": "string"}}},
            "description": "The page; with format=csv, CSV with the total in X-Total-Count and the next "
            "page's cursor in X-Next-Cursor (absent on the last page).",
        },
    },
)
def get_results(
    name: str,
    request: Request,
    verdict: Verdict | None = Query(default=None),
    batch: str | None = Query(default=None, max_length=36, description="A batch id, or the start of one."),
    limit: int = Query(default=100, ge=1, le=1000),
    offset: int = Query(
        default=0, ge=0, le=MAX_ID, description="Rows to skip (each read and dropped: slower deep in a study)."
    ),
    cursor: int | None = Query(
        default=None, ge=0, le=MAX_ID,
        description="The page before's next_cursor: the rows after it, found by index however deep (not with offset).",
    ),
    format: str = Query(default="json", pattern="^(json|csv)$"),
    who: Principal = Depends(principal),
) -> Any:
    """One row per evaluated set, in submission order. Filter participant metadata with
    ``metadata.KEY=VALUE``. Page with ``cursor`` (each page's ``next_cursor``), or ``offset``."""
    allow(who, name, ("read",))
    if cursor is not None and offset:
        raise HTTPFailure(422, "give cursor or offset, not both: a cursor already says where the page starts")
    metadata = {k[len("metadata.") :]: v for k, v in request.query_params.items() if k.startswith("metadata.")}
    total, rows = results_page(
        db_of(request),
        study=name,
        verdict=str(verdict) if verdict else None,
        batch=batch,
        metadata=metadata,
        limit=limit + 1,  # one more than the page: is there a next one?
        offset=offset,
        after=cursor,
    )
    rows, more = rows[:limit], len(rows) > limit
    next_cursor = rows[-1]["job"] if more else None
    if format == "csv":
        headers = {"X-Total-Count": str(total), **({"X-Next-Cursor": str(next_cursor)} if more else {})}
        return PlainTextResponse(results_csv(rows), media_type="text/csv", headers=headers)
    return {
        "study": name, "total": total, "limit": limit, "offset": offset, "next_cursor": next_cursor, "results": rows,
    }


@router.get("/studies/{name}/summary", response_model=SummaryDocument, responses=ERRORS)
def get_summary(name: str, request: Request, who: Principal = Depends(principal)) -> dict[str, Any]:
    """Counts by verdict and preference case, α statistics and β."""
    allow(who, name, ("read",))
    return study_summary(db_of(request), study=name)


@router.get("/studies/{name}/report", response_model=ReportDocument, responses=ERRORS)
def get_report(
    name: str,
    request: Request,
    by: list[str] = Query(default=[], max_length=10, description="Metadata keys to group by (repeat: ?by=a&by=b)."),
    seed: int = Query(default=0, ge=0, le=2**32 - 1, description="Seed of the bootstrap intervals."),
    who: Principal = Depends(principal),
) -> dict[str, Any]:
    """The study as a whole: each participant's current evaluation; groups by study, batch and
    each ``by`` key (verdicts, share adaptable with a Wilson interval, α with a bootstrap
    interval); comparisons between the groups of a key (Newcombe, Fisher, Mann–Whitney)."""
    allow(who, name, ("read",))
    return study_report(db_of(request), study=name, by=by, seed=seed)
