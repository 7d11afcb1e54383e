"""API tokens: the admin token from the settings, and per-study submit and read tokens.

A study token is shown once, when it is created; the database keeps only its SHA-256 (the
tokens are 256 random bits, so a plain hash cannot be searched backwards) and a short prefix
to tell tokens apart in listings.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
from dataclasses import dataclass
from typing import Any

from sqlalchemy import bindparam, select

from service.errors import NotFound
from service.settings import Settings
from service.store.db import Database
from service.store.models import Study, Token, utcnow
from service.studies import get_study
from service.vocabulary import SCOPES

PREFIX = "pfv_"


@dataclass(frozen=True)
class Principal:
    """Who a request comes from."""

    admin: bool
    study_id: int | None = None
    study: str | None = None
    scope: str | None = None
    token_id: int | None = None


def _hash(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


def create_token(db: Database, *, study: str, scope: str, label: str | None = None) -> tuple[str, dict[str, Any]]:
    """A new token for ``study``; returns (the token, its description). The token is not stored."""
    if scope not in SCOPES:
        raise ValueError(f"scope must be one of {', '.join(SCOPES)}, got {scope!r}")
    token = PREFIX + secrets.token_urlsafe(32)
    with db.transaction() as session:
        row = get_study(session, study)
        record = Token(study_id=row.id, scope=scope, token_hash=_hash(token), prefix=token[:12], label=label)
        session.add(record)
        session.flush()
        return token, _describe(record, row.name)


def _describe(token: Token, study: str) -> dict[str, Any]:
    return {
        "id": token.id, "study": study, "scope": token.scope, "prefix": token.prefix, "label": token.label,
        "created_at": token.created_at.isoformat(timespec="seconds"),
        "revoked_at": token.revoked_at.isoformat(timespec="seconds") if token.revoked_at else None,
    }


def list_tokens(db: Database, *, study: str) -> list[dict[str, Any]]:
    with db.reading() as session:
        row = get_study(session, study)
        tokens = session.scalars(select(Token).where(Token.study_id == row.id).order_by(Token.id)).all()
        return [_describe(t, row.name) for t in tokens]


def revoke_token(db: Database, *, token_id: int) -> dict[str, Any]:
    with db.transaction() as session:
        token = session.get(Token, token_id)
        if token is None:
            raise NotFound(f"no token with id {token_id}")
        if token.revoked_at is None:
            token.revoked_at = utcnow()
        study = session.get(Study, token.study_id)
        assert study is not None  # a token's study is a foreign key with ON DELETE CASCADE
        return _describe(token, study.name)


def is_admin_token(*, settings: Settings, token: str) -> bool:
    """Whether ``token`` is the admin token (compared in constant time; a plain str or a SecretStr setting)."""
    secret: Any = settings.admin_token
    if secret is not None and hasattr(secret, "get_secret_value"):
        secret = secret.get_secret_value()
    if not secret:
        return False
    return hmac.compare_digest(token.encode("utf-8", "surrogatepass"), str(secret).encode("utf-8", "surrogatepass"))


def authenticate(db: Database, *, settings: Settings, token: str) -> Principal | None:
    """The principal a bearer token stands for, or None for a wrong or revoked token."""
    if is_admin_token(settings=settings, token=token):
        return Principal(admin=True)
    if not token.startswith(PREFIX):
        return None
    with db.connection() as sql:  # every request asks: Core, the statement built once
        row = sql.execute(_FIND_TOKEN, {"hash": _hash(token)}).first()
    if row is None or row.revoked_at is not None:
        return None
    return Principal(admin=False, study_id=row.study_id, study=row.name, scope=row.scope, token_id=row.id)


_tokens, _studies = Token.__table__, Study.__table__
_FIND_TOKEN = (
    select(_tokens.c.id, _tokens.c.study_id, _tokens.c.scope, _tokens.c.revoked_at, _studies.c.name)
    .join(_studies, _studies.c.id == _tokens.c.study_id)
    .where(_tokens.c.token_hash == bindparam("hash"))
)
