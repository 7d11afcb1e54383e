"""The HTTP API for study apps (FastAPI), calling the same service functions as the command line.

Access: an admin token (``PREFEVAL_ADMIN_TOKEN``) creates studies and tokens; a study's
submit token submits batches and reads that study's batches and jobs; its read token reads
results and summaries. No token or a wrong one is 401; a token of another study or scope
403, naming no other study; a batch or job the token may not see is the same 404 as one that
does not exist. Bodies are checked against ``service.inputs``: bad input is 422 naming the
field (or the participant, trajectory and step), a body over the limit 413; a database or
broker that cannot be reached 503. Nothing of a refused request is written.

One router per resource; ``create_app`` puts them together and builds the app's context
(service.context: settings, database, queue, tracker), which the routes read from
``app.state.context``.
"""

from __future__ import annotations

import gc
from typing import Any

from fastapi import Depends, FastAPI
from pydantic import TypeAdapter

from service.api import batches, health, participation, portable, results, stewardship, studies, suggestions, tokens
from service.api.common import BodyLimit, check_parameters, install_error_handlers
from service.context import Context
from service.inputs import BatchIn, ExclusionRequest, InclusionRequest, StudyIn, TokenRequest, WithdrawalRequest
from service.settings import Settings, install_log_masking

API_VERSION = "1"
REQUEST_BODIES: dict[str, Any] = {
    "StudyIn": StudyIn, "Batch": BatchIn, "TokenRequest": TokenRequest, "WithdrawalRequest": WithdrawalRequest,
    "ExclusionRequest": ExclusionRequest, "InclusionRequest": InclusionRequest,
}
"""Bodies the routes parse themselves (strictly), declared in the document under these names."""


def create_app(settings: Settings | None = None) -> FastAPI:
    install_log_masking()
    settings = settings or Settings.from_env()
    app = FastAPI(
        title="prefeval",
        version=API_VERSION,
        description=(
            "Is each participant's preference compatible with the task? Submit demonstration sets "
            "of a study's participants; prefeval learns each reward with Deep MaxEnt IRL and gives "
            "α, β and a verdict (thesis eq. 3.1, 3.2)."
        ),
        dependencies=[Depends(check_parameters)],  # every route's path and query parameters
    )
    app.state.context = Context.of(settings)
    install_error_handlers(app)
    app.add_middleware(BodyLimit, max_bytes=settings.max_body_bytes, routes=portable.body_caps(settings))
    for module in (health, studies, tokens, batches, results, suggestions, stewardship, portable, participation):
        app.include_router(module.router)
    _declare_bodies(app)
    return app


def app_from_env() -> FastAPI:
    """The app of ``prefeval serve`` (a uvicorn factory: one per API process)."""
    app = create_app(Settings.from_env())
    freeze_startup_objects()
    return app


def freeze_startup_objects() -> None:
    """Import what a submit loads (the environments, and torch with them; the broker's client),
    then move every object alive into the garbage collector's permanent generation. A full
    collection of the ~220,000 objects of a started server took 250-290 ms on the 2-core
    development machine, and it stops every request at once (all 8 clients of
    bench/api_load.py stalled together, its p99); objects made later are collected as usual."""
    # Loaded here, for the freeze: at module level torch would come with every import of the API.
    import prefeval.environments  # noqa: F401
    import service.queue  # noqa: F401

    gc.collect()
    gc.freeze()


def _declare_bodies(app: FastAPI) -> None:
    """Add the schemas of the self-parsed bodies to the OpenAPI document's components."""
    make = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema:
            return app.openapi_schema
        document = make()
        components = document.setdefault("components", {}).setdefault("schemas", {})
        for name, model in REQUEST_BODIES.items():
            schema = TypeAdapter(model).json_schema(ref_template="#/components/schemas/{model}")
            for key, value in schema.pop("$defs", {}).items():
                components.setdefault(key, value)
            components[name] = schema
        app.openapi_schema = document
        return document

    app.openapi = openapi  # type: ignore[method-assign]


__all__ = ["API_VERSION", "app_from_env", "create_app"]
