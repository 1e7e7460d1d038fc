"""What every route module shares: the routers' classes, the documented error answers.

Every protected route needs a valid API key when keys are set
(:func:`service.deps.require_api_key`); the runtime-LER ones an admin key
(:func:`service.deps.require_admin`); the health ones none.
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Depends

from service.deps import JsonRoute, require_admin, require_api_key
from service.errors import ERROR_DESCRIPTIONS
from service.schemas import ErrorResponse

AUTH = (401, 403)
#: The errors a precoder route can answer.
PRECODER_ERRORS = (*AUTH, 404, 409, 413, 422, 429, 503, 504)


def errors(*statuses: int) -> dict[int | str, dict[str, Any]]:
    """Return the OpenAPI ``responses`` of these error statuses (the API's error shape)."""
    return {s: {"model": ErrorResponse, "description": ERROR_DESCRIPTIONS[s]} for s in statuses}


def protected_router(**kwargs: Any) -> APIRouter:
    """Return a router whose routes need an API key (when keys are set)."""
    return APIRouter(route_class=JsonRoute, dependencies=[Depends(require_api_key)], **kwargs)


def admin_router(**kwargs: Any) -> APIRouter:
    """Return a router whose routes need an admin key (when keys are set)."""
    return APIRouter(route_class=JsonRoute, dependencies=[Depends(require_admin)], **kwargs)


def open_router(**kwargs: Any) -> APIRouter:
    """Return a router whose routes need no key (the health checks)."""
    return APIRouter(route_class=JsonRoute, **kwargs)
