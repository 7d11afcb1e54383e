"""Batches and jobs: submit demonstration sets, follow their jobs."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, BackgroundTasks, Depends, Path, Request
from fastapi.security import HTTPAuthorizationCredentials
from starlette.concurrency import run_in_threadpool

from prefeval.demonstrations import parse_demonstration_sets
from service.api.common import (
    BODY_ERRORS,
    ERRORS,
    MAX_ID,
    allow,
    bearer,
    budget_of,
    context_of,
    db_of,
    json_body,
    principal,
    principal_of,
    request_body,
    settings_of,
)
from service.api.documents import BatchDocument, JobDocument, ResubmittedSet, SubmittedDocument
from service.inputs import check_batch_size
from service.read.queries import batch_detail, job_detail
from service.submission import submit_and_publish
from service.tokens import Principal

router = APIRouter(tags=["batches"])


@router.post(
    "/studies/{name}/batches",
    status_code=202,
    response_model=SubmittedDocument,
    openapi_extra=request_body("Batch", "Demonstration sets, as the command line reads them: one set or a list."),
    responses={**ERRORS, **BODY_ERRORS},
)
async def post_batch(
    name: str,
    request: Request,
    background: BackgroundTasks,
    credentials: HTTPAuthorizationCredentials | None = Depends(bearer),
) -> SubmittedDocument:
    """Submit demonstration sets: checked whole, stored in one transaction, then queued.

    The same set sent again is the same job. 202 with the batch id and the job ids;
    ``published: false`` when the broker cannot be reached (the jobs are stored and the
    workers' sweep publishes them).
    """
    # The busiest route: two hops to a thread, one to check the token before the body is read
    # and one to store the batch and mark its jobs published on a single pooled connection (no
    # connection is held while a client sends its body).
    await run_in_threadpool(_submitter, request, name, credentials)
    data = await json_body(request)
    return await run_in_threadpool(_submit, request, name, data, background)


def _submitter(request: Request, name: str, credentials: HTTPAuthorizationCredentials | None) -> None:
    """Refuse anything but a submit token of the study (or the admin's)."""
    allow(principal_of(credentials, db=db_of(request), settings=settings_of(request)), name, ("submit",))


def _submit(request: Request, name: str, data: Any, background: BackgroundTasks) -> SubmittedDocument:
    with budget_of(request).running(), db_of(request).one_connection() as db:
        if isinstance(data, list):  # before a problem is listed for each of millions of items
            check_batch_size(len(data), settings=settings_of(request))
        submitted = submit_and_publish(
            context_of(request),
            db=db,
            study=name,
            raw_sets=parse_demonstration_sets(data, source="request"),
            source="api",
            run_later=background.add_task,  # the embedded mode runs the jobs here, after the answer
        )
    return SubmittedDocument(
        batch_id=submitted.batch_id,
        study=submitted.study,
        job_ids=submitted.job_ids,
        new_job_ids=submitted.new_job_ids,
        published=submitted.published,
        resubmitted=[ResubmittedSet(**r) for r in submitted.resubmitted],
    )


@router.get("/batches/{batch_id}", response_model=BatchDocument, responses=ERRORS)
def get_batch(
    request: Request, batch_id: str = Path(max_length=36), who: Principal = Depends(principal)
) -> dict[str, Any]:
    """A batch's jobs and their states."""
    return batch_detail(db_of(request), batch_id=batch_id, study_id=_scope(who))


@router.get("/jobs/{job_id}", response_model=JobDocument, responses=ERRORS)
def get_job(
    request: Request, job_id: int = Path(ge=1, le=MAX_ID), who: Principal = Depends(principal)
) -> dict[str, Any]:
    """A job: state, progress, attempts, error, and its evaluation once done."""
    return job_detail(db_of(request), job_id=job_id, study_id=_scope(who))


def _scope(who: Principal) -> int | None:
    """The study whose records ``who`` may see (None: the admin, every study). The lookup is
    scoped to it in SQL, so another study's id is the same NotFound, after the same work, as
    an unused one: neither the answer nor its time tells them apart."""
    return None if who.admin else who.study_id
