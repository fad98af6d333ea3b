"""Token check for writes: ingest, calibration changes, recordings.

When ``Settings.token`` (``MOVIN_TOKEN``) is set, a request must carry it as
``Authorization: Bearer <token>`` or ``?token=<token>``. A missing or wrong token gets HTTP 401 (or
WebSocket close 1008) with no detail. Reading (health, sensors, pose stream, metrics) stays open.

Routes use the FastAPI dependency::

    from server.auth import require_token
    @router.post("/api/...", dependencies=[Depends(require_token)])

WebSocket handlers call ``await authorize_websocket(websocket)`` first; it returns False after
closing the socket when the token is wrong.
"""

from __future__ import annotations

import hmac

from fastapi import HTTPException, Request, WebSocket, status

WS_POLICY_VIOLATION = 1008


def _expected(app) -> str | None:
    settings = getattr(app.state, "settings", None)
    return None if settings is None else settings.token


def presented_token(headers, query_params) -> str | None:
    header = headers.get("authorization")
    if header:
        scheme, _, value = header.partition(" ")
        if scheme.lower() == "bearer" and value:
            return value.strip()
        return None
    return query_params.get("token")


def token_ok(expected: str | None, presented: str | None) -> bool:
    if expected is None:
        return True
    if presented is None:
        return False
    return hmac.compare_digest(expected.encode(), presented.encode())


def require_token(request: Request) -> None:
    """FastAPI dependency: 401 unless the request carries the server's token (if one is set)."""
    if not token_ok(_expected(request.app), presented_token(request.headers, request.query_params)):
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, "Unauthorized",
                            headers={"WWW-Authenticate": "Bearer"})


async def authorize_websocket(websocket: WebSocket) -> bool:
    """True if the socket may proceed; otherwise accept, close with 1008 and return False."""
    if token_ok(_expected(websocket.app), presented_token(websocket.headers, websocket.query_params)):
        return True
    await websocket.accept()
    await websocket.close(code=WS_POLICY_VIOLATION)
    return False
