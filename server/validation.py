"""422 answers that name the field and never fail to encode.

FastAPI's own handler echoes each failing ``input`` (and ``ctx``) back; an input of NaN or
Infinity (``json.loads`` reads both) or an integer past Python's digit limit cannot be written as
JSON, so the 422 being built became a 500. ``install(app)`` replaces the handler: every error keeps
its ``type``, ``loc`` (which names the field) and ``msg``; ``input`` and ``ctx`` stay only when they
encode as strict JSON in at most ``MAX_ECHO`` characters.
"""

from __future__ import annotations

import json
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse

MAX_ECHO = 200  # characters of an input echoed back; a 16 MiB document is not


def _encodable(value: Any) -> bool:
    try:
        return len(json.dumps(value, allow_nan=False)) <= MAX_ECHO
    except (TypeError, ValueError, RecursionError):
        return False


def safe_errors(errors: Any) -> list[dict[str, Any]]:
    """pydantic/FastAPI error dicts with only what encodes (see the module docstring)."""
    out = []
    for error in errors:
        item = {"type": str(error.get("type", "")),
                "loc": [part if isinstance(part, int) else str(part) for part in error.get("loc", ())],
                "msg": str(error.get("msg", ""))}
        for key in ("input", "ctx"):
            if key in error and _encodable(error[key]):
                item[key] = error[key]
        out.append(item)
    return out


async def validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
    return JSONResponse({"detail": safe_errors(exc.errors())}, status_code=422)


def install(app: FastAPI) -> None:
    app.add_exception_handler(RequestValidationError, validation_error)
