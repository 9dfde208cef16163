"""Dependencies as Annotated aliases (SettingsDep, StoreDep, TokenDep)."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, HTTPException, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from racelab.api.guard import UNAUTHORIZED, token_matches
from racelab.api.settings import Settings
from racelab.runs import RunStore

#: The bearer scheme of the OpenAPI document ("bearer"). The Guard middleware checks the token before the
#: body is read; this dependency checks it again and declares it on the routes that change state.
bearer_scheme = HTTPBearer(scheme_name="bearer", auto_error=False,
                           description="Authorization: Bearer <RACELAB_API_TOKEN> (reads beyond loopback: "
                           "RACELAB_API_READ_TOKEN or RACELAB_API_TOKEN).")


def get_settings(request: Request) -> Settings:
    """The app's settings."""
    return request.app.state.settings


def get_store(request: Request) -> RunStore:
    """The app's run store."""
    return request.app.state.store


def require_token(
    settings: Annotated[Settings, Depends(get_settings)],
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer_scheme)] = None,
) -> None:
    """Every state-changing request carries the bearer token."""
    if credentials is None or not token_matches(credentials.credentials, settings.token):
        raise HTTPException(status_code=status.HTTP_401_UNAUTHORIZED, detail=UNAUTHORIZED,
                            headers={"WWW-Authenticate": "Bearer"})


SettingsDep = Annotated[Settings, Depends(get_settings)]
StoreDep = Annotated[RunStore, Depends(get_store)]
TokenDep = Annotated[None, Depends(require_token)]
