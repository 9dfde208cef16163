"""Error responses: a JSON response that cannot fail on non-finite numbers, the 422 handler, the documented
error responses of the routes, and the OpenAPI document's security requirements.
"""

from __future__ import annotations

import json
import math
import re
from typing import Any

from fastapi import FastAPI, Request, status
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.utils import get_openapi
from fastapi.responses import JSONResponse

from racelab.api.guard import OPEN_PATHS
from racelab.api.models import NOT_FINITE, ErrorPublic
from racelab.api.settings import Settings


def finite(value: Any, *, names: bool = True) -> Any:
    """`value` with NaN and ±Infinity (numbers JSON does not have) as the strings "NaN", "Infinity" and
    "-Infinity", or as null when not `names`; bytes decoded, and anything else JSON cannot hold as its str().
    """
    if isinstance(value, float):
        if math.isfinite(value):
            return value
        if not names:
            return None
        return "NaN" if math.isnan(value) else ("Infinity" if value > 0 else "-Infinity")
    if value is None or isinstance(value, (bool, int, str)):
        return value
    if isinstance(value, dict):
        return {str(k): finite(v, names=names) for k, v in value.items()}
    if isinstance(value, (list, tuple, set, frozenset)):
        return [finite(v, names=names) for v in value]
    if isinstance(value, bytes):
        return value.decode("utf-8", errors="replace")
    return str(value)


class SafeJSONResponse(JSONResponse):
    """JSONResponse that writes a non-finite number as null (the API's float fields are nullable) instead of
    failing with a 500.
    """

    def render(self, content: Any) -> bytes:
        """The standard JSON, or on a non-finite number the same with such numbers as null."""
        try:
            return super().render(content)
        except (TypeError, ValueError):
            return json.dumps(finite(content, names=False), ensure_ascii=False, allow_nan=False,
                              separators=(",", ":")).encode()


async def validation_error(_request: Request, exc: RequestValidationError) -> JSONResponse:
    """FastAPI's 422 (detail: a list of {loc, msg, type, input}), made so that it always encodes."""
    try:
        detail = []
        for err in exc.errors():
            value = err.get("input")
            non_finite = isinstance(value, float) and not math.isfinite(value)
            detail.append({"loc": [p if isinstance(p, (str, int)) else str(p) for p in err.get("loc", ())],
                           "msg": NOT_FINITE if non_finite else str(err.get("msg", "")),
                           "type": "finite_number" if non_finite else str(err.get("type", "value_error")),
                           **({"input": finite(value)} if "input" in err else {}),
                           **({"ctx": finite(err["ctx"])} if err.get("ctx") and not non_finite else {})})
    except Exception:  # never a 500 for a bad request
        detail = [{"loc": ["body"], "msg": "invalid request", "type": "value_error"}]
    return SafeJSONResponse(status_code=status.HTTP_422_UNPROCESSABLE_CONTENT, content={"detail": detail})


_DESCRIPTIONS = {
    400: "Bad request: a Host header other than localhost on a loopback server, or a malformed Content-Length.",
    401: "No valid bearer token.",
    404: "No such resource (run, experiment, study, preset or report).",
    413: "Request body over the limit (RACELAB_API_MAX_BODY_BYTES).",
    429: "Queue quota reached (RACELAB_API_MAX_QUEUED_RUNS, RACELAB_API_MAX_QUEUED_ENV_STEPS).",
}


def responses(*codes: int) -> dict[int | str, dict[str, Any]]:
    """The documented error responses of a route (422 is FastAPI's own, on every route with inputs)."""
    return {code: {"model": ErrorPublic, "description": _DESCRIPTIONS[code]} for code in codes}


#: Every route can answer these (the Guard middleware); writes also 413.
READ_ERRORS = responses(400, 401)
WRITE_ERRORS = responses(400, 401, 413)


async def method_not_allowed(request: Request, _exc: Exception) -> JSONResponse:
    """405 with an Allow header naming every documented method of the path (Starlette names only those of
    the first route that matches the path).
    """
    path = request.url.path
    allowed = set()
    for template, ops in request.app.openapi().get("paths", {}).items():
        if re.fullmatch(re.sub(r"\\{[^/}]+\\}", "[^/]+", re.escape(template)), path):
            allowed |= {m.upper() for m in ops if m in _METHODS}
    return SafeJSONResponse(status_code=status.HTTP_405_METHOD_NOT_ALLOWED, content={"detail": "Method Not Allowed"},
                            headers={"Allow": ", ".join(sorted(allowed))})


_METHODS = {"get", "put", "post", "delete", "options", "head", "patch", "trace"}


def install(app: FastAPI, settings: Settings) -> None:
    """The 422 and 405 handlers, and an OpenAPI document whose read operations require the bearer scheme when
    the server needs a token for reads.
    """
    app.add_exception_handler(RequestValidationError, validation_error)
    app.add_exception_handler(status.HTTP_405_METHOD_NOT_ALLOWED, method_not_allowed)

    def openapi() -> dict[str, Any]:
        if app.openapi_schema:
            return app.openapi_schema
        schema = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
        schema.setdefault("components", {}).setdefault("securitySchemes", {})["bearer"] = {
            "type": "http", "scheme": "bearer",
            "description": "Authorization: Bearer <RACELAB_API_TOKEN> (reads beyond loopback: "
                           "RACELAB_API_READ_TOKEN or RACELAB_API_TOKEN)."}
        if settings.reads_need_token:
            for path, ops in schema.get("paths", {}).items():
                for method, op in ops.items():
                    if path not in OPEN_PATHS and method in ("get", "head"):
                        op["security"] = [{"bearer": []}]
        app.openapi_schema = schema
        return schema

    app.openapi = openapi  # type: ignore[method-assign]
