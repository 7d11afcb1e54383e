"""A study as one zip archive (admin): service.portable_zip over HTTP, as ``prefeval export``
and ``prefeval import`` on the command line.

The export is written to a temporary folder and sent as a file (its folder removed once it
is sent). The import's body is streamed into a spooled temporary file under its own limit
(``PREFEVAL_MAX_IMPORT_BYTES``, not ``PREFEVAL_MAX_BODY_BYTES``), then checked and imported
in the thread pool, never on the event loop.
"""

from __future__ import annotations

import shutil
import tempfile
from collections.abc import AsyncIterator
from pathlib import Path
from typing import IO, Any

from fastapi import APIRouter, Depends, Query, Request
from fastapi.responses import FileResponse
from starlette.background import BackgroundTask

from service import portable_zip
from service.api.common import BODY_ERRORS, ERRORS, Cap, ErrorDocument, admin, db_of
from service.api.documents import ImportDocument
from service.inputs import Name
from service.settings import Settings
from service.tokens import Principal

router = APIRouter(tags=["export and import"])
IMPORT_PATH = "/studies/import"
ZIP = "application/zip"
SPOOL_BYTES = 8 * 2**20
"""An archive up to this size stays in memory while it is checked; a larger one goes to a file."""


def body_caps(settings: Settings) -> dict[tuple[str, str], Cap]:
    """The routes' own body limits, for BodyLimit."""
    return {("POST", IMPORT_PATH): Cap(settings.max_import_bytes, settings.ENVIRONMENT["max_import_bytes"])}


@router.get(
    "/studies/{name}/export",
    response_class=FileResponse,
    responses={
        **ERRORS,
        200: {"content": {ZIP: {"schema": {"type": "string", "format": "binary"}}},
              "description": "The study's export as one zip archive, NAME-export.zip."},
        409: {"model": ErrorDocument, "description": "The study is preparing, or has jobs queued or running."},
    },
)
def get_export(name: str, request: Request, who: Principal = Depends(admin)) -> FileResponse:
    """Export a study (admin): the files of ``prefeval export``, manifest first, as one zip
    archive, for ``POST /studies/import`` (or, unpacked, ``prefeval import``) elsewhere."""
    folder = Path(tempfile.mkdtemp(prefix="prefeval-export-"))
    path = folder / "export.zip"  # a name of ours: the study's may hold any character
    try:
        with path.open("wb") as out:
            portable_zip.export_archive(db_of(request), study=name, out=out)
    except BaseException:
        shutil.rmtree(folder, ignore_errors=True)
        raise
    return FileResponse(path, media_type=ZIP, filename=f"{name}-export.zip",
                        background=BackgroundTask(shutil.rmtree, folder, ignore_errors=True))


async def archive_body(request: Request) -> AsyncIterator[IO[bytes]]:
    """The body in a spooled temporary file (BodyLimit bounds it), removed after the answer."""
    with tempfile.SpooledTemporaryFile(max_size=SPOOL_BYTES) as spool:
        async for chunk in request.stream():
            spool.write(chunk)
        spool.seek(0)
        yield spool


@router.post(
    IMPORT_PATH,
    status_code=201,
    response_model=ImportDocument,
    openapi_extra={"requestBody": {"required": True, "content": {ZIP: {"schema": {
        "type": "string", "format": "binary",
        "description": "A zip archive as GET /studies/{name}/export writes it."}}}}},
    responses={
        **ERRORS,
        **BODY_ERRORS,
        413: {"model": ErrorDocument, "description": "The archive is over PREFEVAL_MAX_IMPORT_BYTES."},
        409: {"model": ErrorDocument, "description": "A study of that name exists: import it with ?as=NEW_NAME."},
    },
)
def post_import(
    request: Request,
    new_name: Name | None = Query(None, alias="as", description="Import under this name instead of the exported one."),
    who: Principal = Depends(admin),
    archive: IO[bytes] = Depends(archive_body),
) -> dict[str, Any]:
    """Import a study exported by ``GET /studies/{name}/export`` (admin), with the checks of
    ``prefeval import``: 422 naming the member, or the file and line, of the first problem;
    nothing is stored unless all of it is. Its evaluations are not in MLflow yet."""
    return portable_zip.import_archive(db_of(request), archive=archive, name=new_name)
