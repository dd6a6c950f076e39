"""The API's own documentation: /openapi.json, /docs (Swagger UI), /redoc. FastAPI's built-in
routes, served here instead so that CORSAIR_PROTECT=all puts the key on them like on the rest."""

from fastapi import APIRouter, Depends, Request
from fastapi.openapi.docs import (
    get_redoc_html,
    get_swagger_ui_html,
    get_swagger_ui_oauth2_redirect_html,
)
from fastapi.responses import HTMLResponse, JSONResponse

from service.api.deps import require_key

OPENAPI_URL, DOCS_URL, REDOC_URL = "/openapi.json", "/docs", "/redoc"
OAUTH2_REDIRECT_URL = DOCS_URL + "/oauth2-redirect"

router = APIRouter(include_in_schema=False, dependencies=[Depends(require_key)])


def _root(request: Request) -> str:
    return request.scope.get("root_path", "").rstrip("/")


@router.get(OPENAPI_URL)
def openapi(request: Request) -> JSONResponse:
    """The document; behind a root path it names that path as its server, as FastAPI's does."""
    schema, root = request.app.openapi(), _root(request)
    servers = schema.get("servers", [])
    if root and request.app.root_path_in_servers and root not in {s.get("url") for s in servers}:
        schema = {**schema, "servers": [{"url": root}, *servers]}
    return JSONResponse(schema)


@router.get(DOCS_URL)
def swagger_ui(request: Request) -> HTMLResponse:
    root = _root(request)
    return get_swagger_ui_html(
        openapi_url=root + OPENAPI_URL,
        title=f"{request.app.title} - Swagger UI",
        oauth2_redirect_url=root + OAUTH2_REDIRECT_URL,
    )


@router.get(OAUTH2_REDIRECT_URL)
def swagger_ui_redirect() -> HTMLResponse:
    return get_swagger_ui_oauth2_redirect_html()


@router.get(REDOC_URL)
def redoc(request: Request) -> HTMLResponse:
    title = f"{request.app.title} - ReDoc"
    return get_redoc_html(openapi_url=_root(request) + OPENAPI_URL, title=title)
