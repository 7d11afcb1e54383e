"""An export as one zip archive, for the API: ``GET /studies/{name}/export`` and ``POST /studies/import``.

The archive holds the files of service.portable's folder, ``manifest.json`` first and the rest
in its order, deflated, each dated 1980-01-01 (the archive says nothing the manifest does not).
An import unpacks it into a new temporary folder, under the names of that list (never a name
of the archive's own), and hands the folder to ``service.portable.import_study``, which checks
everything as it does for ``prefeval import``.

The archive is hostile until checked, and checked before a byte is unpacked: its central
directory (its size and member count read from the end record, before zipfile parses it, so
a directory of millions of entries costs nothing), then every member: a plain name of the
export (no ``/``, ``\\``, ``..``, drive or absolute path), a regular file (no link, no
folder), not encrypted, stored or deflated, given once, every file there; and the sizes it
declares, in all at most ``UNPACKED_RATIO`` times ``PREFEVAL_MAX_IMPORT_BYTES`` (a zip bomb
is refused by its declaration: zipfile never unpacks more than a member declares, and checks
its CRC as it reads it).
"""

from __future__ import annotations

import os
import shutil
import stat
import struct
import tempfile
import zipfile
import zlib
from collections import Counter
from pathlib import Path
from typing import IO, Any

from service.errors import ExportError
from service.portable import FILES, MANIFEST, MAX_FILE_BYTES, MAX_MANIFEST_BYTES, export_study, import_study
from service.settings import Settings
from service.store.db import Database

MEMBERS = (MANIFEST, *FILES)
"""The archive's members, in its order."""
MAX_DIRECTORY_BYTES = 64 * 1024
"""The central directory: a few hundred bytes for the members above."""
UNPACKED_RATIO = 20
"""The files unpacked, in all, against the largest archive the API takes (JSON deflates to
about a fifth to a tenth of its size)."""
_DATE = (1980, 1, 1, 0, 0, 0)
_END = struct.Struct("<4s4H2LH")  # the end of central directory record
_END_SIGNATURE, _ZIP64_LOCATOR, _ZIP64_LOCATOR_BYTES = b"PK\x05\x06", b"PK\x06\x07", 20
_CHUNK = 1 << 20


def export_archive(db: Database, *, study: str, out: IO[bytes]) -> dict[str, Any]:
    """Write study ``study`` as a zip archive to ``out``; returns the manifest."""
    with tempfile.TemporaryDirectory(prefix="prefeval-export-") as work:
        folder = Path(work) / "export"
        manifest = export_study(db, study=study, out=folder)
        with zipfile.ZipFile(out, "w", compression=zipfile.ZIP_DEFLATED) as archive:
            for name in MEMBERS:
                info = zipfile.ZipInfo(name, date_time=_DATE)
                info.compress_type = zipfile.ZIP_DEFLATED
                info.external_attr = (stat.S_IFREG | 0o644) << 16
                path = folder / name
                with path.open("rb") as source, archive.open(
                    info, "w", force_zip64=path.stat().st_size > zipfile.ZIP64_LIMIT
                ) as member:
                    shutil.copyfileobj(source, member, _CHUNK)
    return manifest


def import_archive(db: Database, *, archive: IO[bytes], name: str | None = None) -> dict[str, Any]:
    """Import the study of the zip ``archive`` as ``import_study`` does; raises ExportError
    naming the member (or the file and line) of the first problem, Conflict when the name is
    taken; stores nothing unless all of it is."""
    _check_directory(archive)
    try:
        with zipfile.ZipFile(archive) as opened:
            members = _members(opened, db.settings)
            with tempfile.TemporaryDirectory(prefix="prefeval-import-") as work:
                folder = Path(work)
                for member in MEMBERS:
                    _unpack(opened, members[member], folder / member)
                return import_study(db, folder=folder, name=name)
    except (zipfile.BadZipFile, zlib.error, EOFError) as exc:
        raise ExportError(f"the archive is damaged: {exc}") from None


def _check_directory(archive: IO[bytes]) -> None:
    """Refuse a central directory larger than an export's, as the end record declares it: found
    as zipfile finds it (the last 22 bytes, else the last signature in the comment's reach)."""
    size = archive.seek(0, os.SEEK_END)
    reach = min(size, _END.size + 0xFFFF)
    archive.seek(size - reach)
    tail = archive.read(reach)
    archive.seek(0)
    if tail[-_END.size:-_END.size + 4] == _END_SIGNATURE and tail[-2:] == b"\0\0":
        at = len(tail) - _END.size
    else:
        at = tail.rfind(_END_SIGNATURE)
    if at < 0 or at + _END.size > len(tail):
        raise ExportError("the body is not a zip archive (GET /studies/{name}/export writes one)")
    entries, directory = _END.unpack_from(tail, at)[4:6]
    if at >= _ZIP64_LOCATOR_BYTES and tail[at - _ZIP64_LOCATOR_BYTES:at - _ZIP64_LOCATOR_BYTES + 4] == _ZIP64_LOCATOR:
        raise ExportError("the archive is a zip64 one: far over what an export through the API holds; refused")
    if entries > len(MEMBERS) or directory > MAX_DIRECTORY_BYTES:
        raise ExportError(
            f"the archive's directory declares {entries:,} members in {directory:,} bytes; an export has "
            f"{len(MEMBERS)} ({', '.join(MEMBERS)}): refused"
        )


def _members(archive: zipfile.ZipFile, settings: Settings) -> dict[str, zipfile.ZipInfo]:
    """Each member checked (see the module), by name; nothing is unpacked yet."""
    limit = min(UNPACKED_RATIO * settings.max_import_bytes, MAX_FILE_BYTES + MAX_MANIFEST_BYTES)
    infos = archive.infolist()
    if len(infos) > len(MEMBERS):
        raise ExportError(f"the archive has {len(infos)} members; an export has {len(MEMBERS)}: refused")
    for info in infos:
        shown = f"member {info.orig_filename!r}"
        parts = info.orig_filename.replace("\\", "/").split("/")
        if "/" in info.orig_filename or "\\" in info.orig_filename or ".." in parts or ":" in info.orig_filename:
            raise ExportError(f"{shown}: a path ('/', '\\', '..', a drive or an absolute one) is refused; "
                              "an export's members are plain file names")
        if info.orig_filename not in MEMBERS or info.filename != info.orig_filename:
            raise ExportError(f"{shown} is not a file of an export ({', '.join(MEMBERS)}): refused")
        mode = info.external_attr >> 16
        if stat.S_ISLNK(mode) or info.is_dir() or (stat.S_IFMT(mode) and not stat.S_ISREG(mode)):
            raise ExportError(f"{shown} is not a regular file (a link, say): refused")
        if info.flag_bits & 0x1:
            raise ExportError(f"{shown} is encrypted: refused")
        if info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
            raise ExportError(f"{shown}: compression method {info.compress_type} is not taken (stored or deflated)")
    counts = Counter(info.orig_filename for info in infos)
    twice = sorted(name for name, count in counts.items() if count > 1)
    if twice:
        raise ExportError(f"member {twice[0]!r} is given twice: refused")
    missing = [name for name in MEMBERS if name not in counts]
    if missing:
        raise ExportError(f"the archive lacks {', '.join(missing)}: not an export")
    declared = sum(info.file_size for info in infos)
    if declared > limit:
        raise ExportError(
            f"the archive's files would unpack to {declared:,} bytes; at most {limit:,} are taken "
            f"({UNPACKED_RATIO} times {settings.ENVIRONMENT['max_import_bytes']}): refused"
        )
    return {info.orig_filename: info for info in infos}


def _unpack(archive: zipfile.ZipFile, info: zipfile.ZipInfo, path: Path) -> None:
    """One member into ``path`` (a name of MEMBERS in a new folder), no more than it declares."""
    written = 0
    with archive.open(info) as source, path.open("xb") as target:
        while block := source.read(_CHUNK):
            written += len(block)
            if written > info.file_size:  # zipfile stops at the declared size; kept in case it did not
                raise ExportError(f"member {info.orig_filename!r} holds more than it declares: refused")
            target.write(block)
