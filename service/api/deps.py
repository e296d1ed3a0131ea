"""Dependencies of the routes as `Annotated` aliases: the runtime, auth, the scene id."""
from __future__ import annotations

import hmac
from typing import Annotated

from fastapi import Depends, Header, HTTPException, Path, Request

from service.runtime import Runtime
from service.settings import Settings
from service.store.base import SCENE_ID_PATTERN


def get_runtime(request: Request) -> Runtime:
    return request.app.state.runtime


def get_settings(request: Request) -> Settings:
    return request.app.state.runtime.settings


RuntimeDep = Annotated[Runtime, Depends(get_runtime)]
SettingsDep = Annotated[Settings, Depends(get_settings)]

SceneId = Annotated[str, Path(pattern=SCENE_ID_PATTERN, min_length=1, max_length=64,
                              description="1 to 64 characters of A-Z a-z 0-9 _ . -, not starting with '.'",
                              examples=["office"])]


def _equal(given: str, expected: str) -> bool:
    # Constant time in the content of the secret, so timing reveals nothing of a prefix.
    return hmac.compare_digest(given.encode("utf-8"), expected.encode("utf-8"))


def require_admin(settings: SettingsDep,
                  authorization: Annotated[str | None, Header(description="Bearer <RELOC_ADMIN_TOKEN>")] = None,
                  ) -> None:
    if not settings.admin_token:
        raise HTTPException(503, "admin endpoints are disabled: set RELOC_ADMIN_TOKEN to enable them")
    scheme, _, token = (authorization or "").partition(" ")
    ok = scheme.lower() == "bearer" and _equal(token.strip(), settings.admin_token)
    if not ok:
        raise HTTPException(401, "missing or wrong admin token (Authorization: Bearer <token>)",
                            headers={"WWW-Authenticate": "Bearer"})


def require_api_key(settings: SettingsDep,
                    x_api_key: Annotated[str | None,
                                         Header(description="client key; needed when RELOC_API_KEYS is set")] = None,
                    ) -> None:
    keys = settings.api_key_list
    if not keys:
        return
    given = x_api_key or ""
    # Compare with every key (no early exit) so timing does not tell which one nearly matched.
    matched = False
    for key in keys:
        matched |= _equal(given, key)
    if not matched:
        raise HTTPException(401, "missing or wrong X-API-Key", headers={"WWW-Authenticate": "ApiKey"})


AdminAuth = Depends(require_admin)
ApiKeyAuth = Depends(require_api_key)
