"""Optional bearer API keys: ``api_keys_file`` names a file of keys, one per line.

When it is set, every ``/v1`` route requires ``Authorization: Bearer <key>`` (401 without
one, 403 with an unknown one; problem+json); health, readiness, metrics and the docs stay
open. The scheme is declared in the OpenAPI document (``HTTPBearer``), so generated clients
send the token. Keys are compared in constant time; the file is read at start.
"""

from __future__ import annotations

import hmac
from pathlib import Path
from typing import Any

from fastapi import Depends, HTTPException
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from service.http.problem_details import Problem

bearer = HTTPBearer(auto_error=False, description="An API key from the server's api_keys_file")
ERRORS: dict[int | str, dict[str, Any]] = {
    401: {"model": Problem, "description": "No API key (send Authorization: Bearer <key>)"},
    403: {"model": Problem, "description": "The API key is not valid"},
}


def read_keys(path: Path) -> tuple[bytes, ...]:
    keys = []
    for line in Path(path).read_text().splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            keys.append(line.encode())
    if not keys:
        raise ValueError(f"api_keys_file {path} holds no key (one per line; # starts a comment)")
    return tuple(keys)


def require_key(keys: tuple[bytes, ...]):
    """A FastAPI dependency accepting only requests that carry one of ``keys``."""

    async def check(credentials: HTTPAuthorizationCredentials | None = Depends(bearer)) -> None:
        if credentials is None:
            raise HTTPException(
                401,
                "this server requires an API key: send Authorization: Bearer <key>",
                headers={"WWW-Authenticate": "Bearer"},
            )
        given = credentials.credentials.encode()
        if not any(hmac.compare_digest(given, key) for key in keys):
            raise HTTPException(
                403,
                "the API key is not valid for this server",
                headers={"WWW-Authenticate": 'Bearer error="invalid_token"'},
            )

    return check
