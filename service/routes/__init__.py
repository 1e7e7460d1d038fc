"""The HTTP routes (docs/api.md), one module per resource; each route parses, runs, encodes.

- :mod:`~service.routes.precoder`: ``POST /precoder`` (and the method-implying
  ``/precoder/optimal``, ``/precoder/rzf``), ``POST /precoder/batch``;
- :mod:`~service.routes.multiuser`: ``POST /precoder/multiuser``;
- :mod:`~service.routes.lers`: ``GET /lers``, ``GET /ler/{ler_id}/basis``,
  ``PUT/GET/DELETE /lers/{ler_id}``;
- :mod:`~service.routes.operator`: ``GET /ler/{ler_id}/pattern``, ``GET /methods``,
  the operator's page ``/`` and ``/docs``;
- :mod:`~service.routes.health`: ``GET /healthz``, ``GET /readyz``, ``GET /metrics``.

Every precoder route runs the engine's one pipeline (:class:`service.engine.Engine`);
errors are raised and mapped to HTTP in one place (:mod:`service.errors`).
"""

from __future__ import annotations

from fastapi import FastAPI

from service.routes import health, lers, multiuser, operator, precoder


def install_routes(app: FastAPI) -> None:
    """Add every route of the API, the operator's page and ``/docs`` to ``app``."""
    for router in (
        precoder.router,
        multiuser.router,
        lers.router,
        lers.admin,
        operator.router,
        health.metrics_router,
        health.router,
    ):
        app.include_router(router)
    operator.install_ui(app)
