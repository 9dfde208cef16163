"""Dependencies as Annotated aliases (SettingsDep, StoreDep, TokenDep)."""

from __future__ import annotations

import hmac
from typing import Annotated

from fastapi import Depends, Header, HTTPException, Request, status

from racelab.api.settings import Settings
from racelab.runs import RunStore


def get_settings(request: Request) -> Settings:
    """The app's settings."""
    return request.app.state.settings


def get_store(request: Request) -> RunStore:
    """The app's run store."""
    return request.app.state.store


def require_token(
    settings: Annotated[Settings, Depends(get_settings)],
    authorization: Annotated[str | None, Header(description="Bearer <RACELAB_API_TOKEN>")] = None,
) -> None:
    """Every state-changing request carries the bearer token."""
    expected = settings.token
    given = authorization[7:] if authorization and authorization.lower().startswith("bearer ") else None
    if not expected or not given or not hmac.compare_digest(given.encode(), expected.encode()):
        raise HTTPException(
            status_code=status.HTTP_401_UNAUTHORIZED,
            detail="a valid bearer token is required (Authorization: Bearer <RACELAB_API_TOKEN>)",
            headers={"WWW-Authenticate": "Bearer"},
        )


SettingsDep = Annotated[Settings, Depends(get_settings)]
StoreDep = Annotated[RunStore, Depends(get_store)]
TokenDep = Annotated[None, Depends(require_token)]
