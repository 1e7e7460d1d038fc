"""The operator's page and the API's documentation, served offline from the package.

- ``GET /``: the operator's page (``static/index.html``, with ``app.js`` and
  ``style.css`` under ``/ui/static/``): plain HTML and JavaScript that calls the
  API itself (``GET /lers``, ``GET /methods``, ``POST /precoder``, ``GET
  /ler/{ler_id}/pattern``), sending the API key pasted into it as ``X-API-Key``.
- ``GET /docs``: Swagger UI, its JavaScript and CSS served under
  ``/ui/swagger/`` from the ``swagger-ui-bundle-v2`` package (Swagger UI's
  release files, Apache-2.0), instead of FastAPI's default CDN. ReDoc, which
  loads from a CDN too, is not served.

The page, its files and the documentation hold no data, so they need no key
(like ``/openapi.json``); every request the page makes for data does.
"""

from __future__ import annotations

from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.openapi.docs import get_swagger_ui_html, get_swagger_ui_oauth2_redirect_html
from starlette.responses import HTMLResponse, Response
from starlette.staticfiles import StaticFiles
from swagger_ui_bundle import swagger_ui_path

STATIC_DIR = Path(__file__).resolve().parent / "static"
STATIC_URL = "/ui/static"
SWAGGER_URL = "/ui/swagger"
DOCS_URL = "/docs"
OAUTH2_REDIRECT_URL = "/docs/oauth2-redirect"


def install_ui(app: FastAPI) -> None:
    """Add the operator's page, its static files and the offline ``/docs`` to ``app``.

    ``app`` must be built with ``docs_url=None`` and ``redoc_url=None``.
    """
    index = (STATIC_DIR / "index.html").read_bytes()

    @app.get("/", include_in_schema=False)
    async def operator_page() -> Response:
        return HTMLResponse(index, headers={"Cache-Control": "no-cache"})

    @app.get(DOCS_URL, include_in_schema=False)
    async def swagger_ui(request: Request) -> HTMLResponse:
        root = request.scope.get("root_path", "")
        return get_swagger_ui_html(
            openapi_url=f"{root}{app.openapi_url}",
            title=f"{app.title} - Swagger UI",
            oauth2_redirect_url=f"{root}{OAUTH2_REDIRECT_URL}",
            swagger_js_url=f"{root}{SWAGGER_URL}/swagger-ui-bundle.js",
            swagger_css_url=f"{root}{SWAGGER_URL}/swagger-ui.css",
            swagger_favicon_url=f"{root}{SWAGGER_URL}/favicon-32x32.png",
            # No badge from the online validator: nothing is loaded from outside.
            swagger_ui_parameters={"validatorUrl": None},
        )

    @app.get(OAUTH2_REDIRECT_URL, include_in_schema=False)
    async def swagger_ui_redirect() -> HTMLResponse:
        return get_swagger_ui_oauth2_redirect_html()

    app.mount(STATIC_URL, StaticFiles(directory=STATIC_DIR), name="ui-static")
    app.mount(SWAGGER_URL, StaticFiles(directory=Path(str(swagger_ui_path))), name="ui-swagger")
