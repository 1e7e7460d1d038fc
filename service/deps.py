"""Typed FastAPI dependencies and the JSON-parsing route class of the service.

- :data:`EngineDep`: the app's :class:`~service.engine.Engine` (built by the lifespan).
- :func:`require_api_key`: when ``PRECODER_API_KEYS`` is set, a valid ``X-API-Key``
  header (401 when missing, 403 when wrong); every route but the health ones uses it.
- :func:`require_admin`: the same, and the key must have the admin role (403
  ``admin_role_required`` otherwise); the runtime-LER routes use it.
- :class:`JsonRoute`: parses request bodies with orjson, which refuses
  ``NaN``, ``Infinity``, numbers that overflow to infinity (``1e309``) and
  nesting deeper than 1024 as invalid JSON (422), where the standard library
  would accept the first three and fail on the last with a 500-prone
  RecursionError. It also refuses query parameters the route does not declare
  (422): ``POST /precoder?threshold_db=-100`` must not be served silently with
  the LER's looser default threshold, as a misspelt body field is not either.
- :func:`direct_call`: marks an endpoint ``(body, engine, request)`` whose valid
  JSON bodies :class:`JsonRoute` validates and passes to it itself, without
  FastAPI's dependency resolution (four nested dependency calls on every
  request, the largest share of the framework's time on ``POST /precoder``);
  any other body goes through FastAPI's own handler, so errors are its own.

Dependencies are ``async`` on purpose: FastAPI runs synchronous ones in a
thread, which would cost the real-time path tens of microseconds each.
"""

from __future__ import annotations

import hmac
from collections.abc import Awaitable, Callable
from typing import Annotated, Any, get_type_hints

import orjson
from fastapi import Depends, Request, Security
from fastapi.dependencies.models import Dependant
from fastapi.routing import APIRoute
from fastapi.security import APIKeyHeader
from pydantic import BaseModel
from starlette.responses import Response

from service.engine import Engine
from service.errors import AdminRequired, Forbidden, InvalidRequest, Unauthorized


class _OrjsonRequest(Request):
    async def json(self) -> Any:
        if not hasattr(self, "_json"):
            self._json = orjson.loads(await self.body())
        return self._json


def _query_names(dependant: Dependant) -> frozenset[str]:
    """Return the query parameters ``dependant`` and its sub-dependencies declare."""
    names = {param.alias for param in dependant.query_params}
    for sub in dependant.dependencies:
        names |= _query_names(sub)
    return frozenset(names)


def refuse_unknown_query(request: Request, known: frozenset[str]) -> None:
    """Return if every query parameter of ``request`` is in ``known``; raise 422 otherwise."""
    unknown = sorted(set(request.query_params) - known)
    if unknown:
        shown = ", ".join(repr(name[:64]) for name in unknown[:5])
        takes = ", ".join(sorted(known)) or "none"
        raise InvalidRequest(
            f"unknown query parameter(s) {shown} for {request.url.path[:64]} (it takes: {takes})"
        )


Endpoint = Callable[..., Awaitable[Response]]


def direct_call(endpoint: Endpoint) -> Endpoint:
    """Mark ``endpoint(body, engine, request)`` to be called by :class:`JsonRoute` directly.

    Its ``body`` annotation is the body model. The endpoint must need nothing else
    from FastAPI: its other dependencies (the API key) are the route's, which
    :class:`JsonRoute` checks itself before the body is read.
    """
    endpoint.__direct_call__ = True  # type: ignore[attr-defined]
    return endpoint


def _is_json(content_type: str | None) -> bool:
    """Return whether a ``Content-Type`` header value is ``application/json``."""
    return content_type is not None and (
        content_type.partition(";")[0].strip().lower() == "application/json"
    )


class JsonRoute(APIRoute):
    """An APIRoute whose bodies are parsed by orjson (strict JSON), undeclared query refused."""

    def get_route_handler(self) -> Callable[[Request], Awaitable[Response]]:
        """Return the route's handler, fed with orjson-parsing requests, keys checked first."""
        handler = super().get_route_handler()
        known = _query_names(self.dependant)
        calls = {dependency.dependency for dependency in self.dependencies}
        # The key is checked before the body is read or parsed: without a valid key a
        # request learns nothing, not even whether its body is valid JSON.
        check = require_admin if require_admin in calls else None
        if check is None and require_api_key in calls:
            check = require_api_key
        endpoint = self.endpoint
        body_model: type[BaseModel] | None = None
        if getattr(endpoint, "__direct_call__", False):
            body_model = get_type_hints(endpoint)["body"]

        async def orjson_handler(request: Request) -> Response:
            if check is not None and request.app.state.api_keys:
                await check(request, request.headers.get(api_key_header.model.name))
            if request.scope.get("query_string"):  # the real-time path has none: no cost
                refuse_unknown_query(request, known)
            parsing = _OrjsonRequest(request.scope, request.receive)
            if body_model is not None and _is_json(request.headers.get("content-type")):
                try:
                    body = body_model.model_validate(await parsing.json())
                except Exception:  # invalid JSON or body, a failed read: FastAPI's handler
                    pass  # answers it as it always has (422, 400), from the body it kept
                else:
                    return await endpoint(
                        body=body, engine=request.app.state.engine, request=parsing
                    )
            return await handler(parsing)  # the body, read once, is kept by ``parsing``

        return orjson_handler


async def get_engine(request: Request) -> Engine:
    """Return the app's engine (set up by the lifespan)."""
    return request.app.state.engine


EngineDep = Annotated[Engine, Depends(get_engine)]

api_key_header = APIKeyHeader(
    name="X-API-Key",
    auto_error=False,
    description="needed only when the server sets PRECODER_API_KEYS",
)


def _matches(given: bytes, keys: frozenset[bytes]) -> bool:
    """Return whether ``given`` is one of ``keys``, compared with every key in constant time."""
    return bool(sum(hmac.compare_digest(given, k) for k in keys))


async def require_api_key(
    request: Request, key: Annotated[str | None, Security(api_key_header)]
) -> None:
    """Return if API keys are off or ``key`` is one of them; raise 401/403 otherwise."""
    keys: frozenset[bytes] = request.app.state.api_keys
    if not keys:
        return
    if not key:
        raise Unauthorized("this server needs an API key: send it in the X-API-Key header")
    # Compare with every key, in constant time each, so timing reveals nothing.
    if not _matches(key.encode("utf-8", "replace"), keys):
        raise Forbidden("the X-API-Key header does not hold a valid API key")


async def require_admin(
    request: Request, key: Annotated[str | None, Security(api_key_header)]
) -> None:
    """Return if API keys are off or ``key`` has the admin role; raise 401/403 otherwise."""
    await require_api_key(request, key)
    if not request.app.state.api_keys:
        return
    assert key is not None  # require_api_key refused a missing one
    if not _matches(key.encode("utf-8", "replace"), request.app.state.admin_keys):
        raise AdminRequired(
            "this route needs an API key with the admin role (PRECODER_API_KEYS: key:admin)"
        )
