"""A study's results (paged, filtered, JSON or CSV) and its summary (read tokens)."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Depends, Query, Request
from fastapi.responses import PlainTextResponse

from service.api.common import ERRORS, MAX_ID, allow, db_of, principal
from service.reports import results_csv, results_page, study_summary
from service.schema import ResultsPage, SummaryDocument, Verdict
from service.tokens import Principal

router = APIRouter(tags=["results"])


@router.get(
    "/studies/{name}/results",
    response_model=ResultsPage,
    responses={
        **ERRORS,
        200: {
            "content": {"text/csv": {"schema": {"type": "string"}}},
            "description": "The page; with format=csv, CSV with the total in X-Total-Count.",
        },
    },
)
def get_results(
    name: str,
    request: Request,
    verdict: Verdict | None = Query(default=None),
    batch: str | None = Query(default=None, max_length=36, description="A batch id, or the start of one."),
    limit: int = Query(default=100, ge=1, le=1000),
    offset: int = Query(default=0, ge=0, le=MAX_ID),
    format: str = Query(default="json", pattern="^(json|csv)$"),
    who: Principal = Depends(principal),
) -> Any:
    """One row per participant. Filter participant metadata with ``metadata.KEY=VALUE``."""
    allow(who, name, ("read",))
    metadata = {k[len("metadata.") :]: v for k, v in request.query_params.items() if k.startswith("metadata.")}
    total, rows = results_page(
        db_of(request),
        study=name,
        verdict=str(verdict) if verdict else None,
        batch=batch,
        metadata=metadata,
        limit=limit,
        offset=offset,
    )
    if format == "csv":
        return PlainTextResponse(results_csv(rows), media_type="text/csv", headers={"X-Total-Count": str(total)})
    return {"study": name, "total": total, "limit": limit, "offset": offset, "results": rows}


@router.get("/studies/{name}/summary", response_model=SummaryDocument, responses=ERRORS)
def get_summary(name: str, request: Request, who: Principal = Depends(principal)) -> dict[str, Any]:
    """Counts by verdict and preference case, α statistics and β."""
    allow(who, name, ("read",))
    return study_summary(db_of(request), study=name)
