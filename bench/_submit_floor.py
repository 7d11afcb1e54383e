"""The floor under a submit (bench/submit_cost.py --floor): a FastAPI app whose route does what
the HTTP stack of ``POST /studies/{name}/batches`` does and nothing of prefeval's work.

The route is a coroutine that hops to a thread (where the submit checks its token), reads the
body on the event loop, decodes it, hops to a thread again (where the submit stores and
publishes) and answers a small JSON document through a response model, as the submit does.
No database, broker, token or check: what is left is uvicorn, Starlette, FastAPI, the thread
pool and the JSON, on the same event loop and parser as ``prefeval serve``.
"""

from __future__ import annotations

import json
from typing import Any

from fastapi import FastAPI, Request
from pydantic import BaseModel
from starlette.concurrency import run_in_threadpool

app = FastAPI()


class Answer(BaseModel):
    batch_id: str
    study: str
    job_ids: list[int]
    new_job_ids: list[int]
    published: bool


def _nothing(*_: Any) -> None:
    return None


def _answer(name: str, data: Any) -> Answer:
    return Answer(batch_id="0" * 36, study=name, job_ids=[len(data)], new_job_ids=[len(data)], published=True)


@app.get("/health")
def health() -> dict[str, str]:
    return {"status": "ok"}


@app.post("/studies/{name}/batches", status_code=202, response_model=Answer)
async def post_batch(name: str, request: Request) -> Answer:
    await run_in_threadpool(_nothing, name)
    data = json.loads(await request.body())
    return await run_in_threadpool(_answer, name, data)
