"""Every error the API answers, and the one place that maps exceptions to HTTP.

Routes and the layers under them raise :class:`ApiError` subclasses (or let
store and validation errors through); :func:`install_error_handlers` turns
each into ``{"error": {"code": "...", "message": "..."}}`` with its status,
the API's shape (docs/api.md, "Errors"). Nothing else builds an error response:
the body-size middleware calls :func:`error_response` too.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from typing import Any, ClassVar

import orjson
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.responses import Response

from precoder.store.base import BasisNotFound, CorruptRecord, StoreError, StoreUnavailable

log = logging.getLogger("service")


class ApiError(Exception):
    """An error with its HTTP status, a stable machine code and a message a user can act on."""

    status: ClassVar[int] = 400
    code: ClassVar[str] = "bad_request"

    def __init__(self, message: str, headers: Mapping[str, str] | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.headers = dict(headers or {})


class InvalidRequest(ApiError):
    """The body or a parameter is malformed (422)."""

    status = 422
    code = "invalid_request"


class ThresholdTooLoose(ApiError):
    """The request asks for a threshold above the LER's configured one (422)."""

    status = 422
    code = "threshold_too_loose"


class BatchTooLarge(ApiError):
    """A batch holds more users than ``PRECODER_MAX_BATCH`` (422)."""

    status = 422
    code = "batch_too_large"


class RequestTooCostly(ApiError):
    """The request's predicted compute exceeds its deadline (422, refused before any work)."""

    status = 422
    code = "request_too_costly"


class TooManyUsers(ApiError):
    """A multi-user request names more users than ``PRECODER_MAX_USERS`` (422)."""

    status = 422
    code = "too_many_users"


class DuplicateUsers(ApiError):
    """Two users of a multi-user request are at the same position (422)."""

    status = 422
    code = "duplicate_users"


class PositionNotComputable(ApiError):
    """The user position gives no finite steering vector or result (422)."""

    status = 422
    code = "position_not_computable"


class Unauthorized(ApiError):
    """No ``X-API-Key`` header while API keys are configured (401)."""

    status = 401
    code = "missing_api_key"


class Forbidden(ApiError):
    """An ``X-API-Key`` that is not one of the configured keys (403)."""

    status = 403
    code = "invalid_api_key"


class AdminRequired(ApiError):
    """A valid ``X-API-Key`` without the admin role, on a route that needs it (403)."""

    status = 403
    code = "admin_role_required"


class LerFromConfig(ApiError):
    """A PUT or DELETE of an LER the configuration file defines (409)."""

    status = 409
    code = "ler_from_config"


class QuotaExceeded(ApiError):
    """A PUT would take the runtime LERs past ``PRECODER_MAX_RUNTIME_LERS`` or
    ``PRECODER_MAX_RUNTIME_COLUMNS`` (409: delete one, or raise the quota)."""

    status = 409
    code = "quota_exceeded"


class UnknownLer(ApiError):
    """The LER id is not in the configuration (404)."""

    status = 404
    code = "unknown_ler"


class ServerOverloaded(ApiError):
    """The worker holds ``PRECODER_LIMIT_CONCURRENCY`` connections or requests (503)."""

    status = 503
    code = "server_overloaded"


class RequestTimeout(ApiError):
    """A request's head or body did not arrive within ``PRECODER_READ_TIMEOUT_S`` (408)."""

    status = 408
    code = "request_timeout"


class BodyTooLarge(ApiError):
    """The request body exceeds ``PRECODER_MAX_BODY_BYTES`` (413)."""

    status = 413
    code = "body_too_large"


class HeadersTooLarge(ApiError):
    """The request line and headers exceed ``PRECODER_MAX_HEADER_BYTES`` (431)."""

    status = 431
    code = "headers_too_large"


class SolverBusy(ApiError):
    """Too many heavy solves are already waiting (429, with Retry-After)."""

    status = 429
    code = "solver_busy"


class BasisNotBuilt(ApiError):
    """The LER has no usable basis yet: not built, being built, or refused (409, Retry-After).

    A resource not ready, not a server fault: a 4xx, so that a load balancer ejecting
    hosts on 5xx keeps a healthy server.
    """

    status = 409
    code = "basis_not_built"


class BasisBuildFailed(ApiError):
    """The build of a runtime LER's current definition failed (409, no retry until a new PUT)."""

    status = 409
    code = "basis_build_failed"


class BasisStale(ApiError):
    """The stored basis was built for another configuration of the LER (409, Retry-After)."""

    status = 409
    code = "basis_stale"


class BasisUnavailable(ApiError):
    """The store is unreachable and no basis of the LER is loaded (503, with Retry-After)."""

    status = 503
    code = "basis_unavailable"


class SolverFailed(ApiError):
    """The heavy-solver process failed (crashed, or its store read failed) (503)."""

    status = 503
    code = "solver_failed"


class SolverTimeout(ApiError):
    """A heavy solve did not finish within ``PRECODER_HEAVY_TIMEOUT_S`` (504)."""

    status = 504
    code = "solver_timeout"


#: Statuses the routes document; the OpenAPI document lists these for each route.
ERROR_DESCRIPTIONS: Mapping[int, str] = {
    401: "missing X-API-Key (only when PRECODER_API_KEYS is set)",
    403: "invalid X-API-Key, or (PUT/DELETE/GET /lers/{ler_id}) a key without the admin role "
    "(only when PRECODER_API_KEYS is set)",
    404: "unknown LER",
    409: "the LER's basis is not built yet, being built, or stale (`basis_not_built`, "
    "`basis_stale`, with Retry-After), or its build failed (`basis_build_failed`, saying why: "
    "a new PUT retries it); PUT/DELETE /lers/{ler_id}: the LER is defined by the "
    "configuration file and cannot be replaced or deleted",
    413: "request body larger than PRECODER_MAX_BODY_BYTES",
    422: "invalid request: malformed or non-JSON body, NaN/Infinity, wrong shapes or types, "
    "unknown fields, methods or query parameters, threshold looser than the LER's, batch too "
    "large, too many or duplicate users (POST /precoder/multiuser), predicted compute beyond "
    "the request's deadline (`request_too_costly`, naming the limit and the largest batch that "
    "fits)",
    429: "too many heavy solves waiting (Retry-After)",
    503: "the store is unreachable and no basis of the LER is loaded (Retry-After)",
    504: "heavy solve exceeded PRECODER_HEAVY_TIMEOUT_S",
}


def error_body(code: str, message: str) -> bytes:
    """Return the error body ``{"error": {"code", "message"}}`` as JSON bytes."""
    return orjson.dumps({"error": {"code": code, "message": message}})


def error_response(
    status: int, code: str, message: str, headers: Mapping[str, str] | None = None
) -> Response:
    """Return the error response ``{"error": {"code", "message"}}``."""
    body = error_body(code, message)
    return Response(body, status_code=status, media_type="application/json", headers=headers)


def _location(loc: Sequence[Any]) -> str:
    parts = [str(p) for p in loc if p != "body"] if len(loc) > 1 else [str(p) for p in loc]
    return ".".join(parts) or "body"


def _validation_message(exc: RequestValidationError) -> str:
    messages = []
    for item in exc.errors():
        if item.get("type") == "json_invalid":
            reason = (item.get("ctx") or {}).get("error", "")
            messages.append(f"body is not valid JSON: {reason}".rstrip(": "))
            continue
        message = f"{_location(item.get('loc', ()))}: {item.get('msg', 'invalid')}"
        if _is_position_bound(item):
            message += " (positions are in the LER's unit, wavelengths or m: see GET /lers)"
        messages.append(message)
    return "; ".join(messages[:10]) or "invalid request"


def _is_position_bound(item: Mapping[str, object]) -> bool:
    """Return whether a validation error is a user position's coordinate out of range."""
    loc = item.get("loc", ())
    bound = item.get("type") in ("less_than_equal", "greater_than_equal")
    return bound and isinstance(loc, tuple) and any(p in ("user", "users") for p in loc)


_STATUS_CODES: Mapping[int, str] = {
    400: "bad_request",
    404: "not_found",
    405: "method_not_allowed",
    413: "body_too_large",
    415: "unsupported_media_type",
}


async def _handle_api_error(_request: Request, exc: Exception) -> Response:
    assert isinstance(exc, ApiError)
    return error_response(exc.status, exc.code, exc.message, exc.headers)


def _not_json(request: Request, exc: RequestValidationError) -> str | None:
    """Return why a body was not read as JSON (its declared media type), or None."""
    if not any(tuple(item.get("loc", ()))[:1] == ("body",) for item in exc.errors()):
        return None
    content_type = request.headers.get("content-type", "")
    media = content_type.partition(";")[0].strip().lower()
    if media == "application/json" or media.endswith("+json"):
        return None
    got = f"got Content-Type {content_type[:64]!r}" if content_type else "no Content-Type"
    return f"the body must be JSON sent with Content-Type: application/json ({got})"


async def _handle_validation(request: Request, exc: Exception) -> Response:
    assert isinstance(exc, RequestValidationError)
    message = _not_json(request, exc) or _validation_message(exc)
    return error_response(422, InvalidRequest.code, message)


def _allowed_methods(request: Request) -> str:
    """Return every method some route of the app answers at the request's path (``Allow``).

    Starlette's own 405 names the methods of the first route whose path matched;
    ``/lers/{ler_id}`` is three routes (PUT, GET, DELETE), one per operation.
    """
    methods: set[str] = set()
    for route in request.app.router.routes:
        regex = getattr(route, "path_regex", None)
        if regex is not None and regex.match(request.scope["path"]):
            methods |= set(getattr(route, "methods", None) or ())
    return ", ".join(sorted(methods))


async def _handle_http(request: Request, exc: Exception) -> Response:
    assert isinstance(exc, StarletteHTTPException)
    code = _STATUS_CODES.get(exc.status_code, "http_error")
    if exc.status_code == 405:
        headers = {**(exc.headers or {}), "Allow": _allowed_methods(request)}
        return error_response(405, code, str(exc.detail), headers)
    if exc.status_code == 400:
        # FastAPI's answer to a body it could not even parse (e.g. absurd nesting).
        return error_response(422, InvalidRequest.code, f"body could not be parsed: {exc.detail}")
    return error_response(exc.status_code, code, str(exc.detail), exc.headers)


async def _handle_store(request: Request, exc: Exception) -> Response:
    assert isinstance(exc, StoreError)
    retry_after = str(request.app.state.settings.retry_after_s)
    status, code = 503, "store_error"
    if isinstance(exc, BasisNotFound | CorruptRecord):  # the store answered: nothing usable
        status, code = BasisNotBuilt.status, BasisNotBuilt.code
    elif isinstance(exc, StoreUnavailable):
        code = BasisUnavailable.code
    return error_response(status, code, str(exc), {"Retry-After": retry_after})


async def _handle_unexpected(_request: Request, exc: Exception) -> Response:
    log.exception("unexpected error", exc_info=exc)
    return error_response(500, "internal_error", "internal error; the server logged the details")


def install_error_handlers(app: FastAPI) -> None:
    """Register the exception-to-HTTP mapping on ``app`` (the only one in the service)."""
    app.add_exception_handler(ApiError, _handle_api_error)
    app.add_exception_handler(RequestValidationError, _handle_validation)
    app.add_exception_handler(StarletteHTTPException, _handle_http)
    app.add_exception_handler(StoreError, _handle_store)
    app.add_exception_handler(Exception, _handle_unexpected)
