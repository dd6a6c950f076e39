"""The web viewer: `GET /` sends a browser to `/viewer/`, a static page built from viewer/
(three.js and the page's TypeScript, bundled at set-up into service/api/static/, shipped with
the service: nothing is fetched from elsewhere at run time).

The page is code, not data: it is served without a key even when CORSAIR_PROTECT=all (a browser
cannot send X-API-Key on a navigation); everything it shows comes from the API, with the key
the user types into it.
"""

from pathlib import Path

from fastapi import APIRouter, FastAPI, Request
from fastapi.responses import RedirectResponse
from starlette.staticfiles import StaticFiles
from starlette.types import Message, Receive, Scope, Send

from service.errors import ViewerNotBuilt

STATIC_DIR = Path(__file__).resolve().parents[1] / "static"
PREFIX = "/viewer"
# Scripts and styles from this origin only, API calls to it only; WebGL needs nothing more.
SECURITY_HEADERS = {
    "content-security-policy": "default-src 'self'; script-src 'self'; style-src 'self' "
    "'unsafe-inline'; img-src 'self' data: blob:; connect-src 'self'; object-src 'none'; "
    "base-uri 'none'; frame-ancestors 'none'",
    "x-content-type-options": "nosniff",
    "referrer-policy": "no-referrer",
}

router = APIRouter(include_in_schema=False)


@router.get("/")
def root(request: Request) -> RedirectResponse:
    """A browser opening the service lands on the viewer."""
    return RedirectResponse(request.scope.get("root_path", "").rstrip("/") + PREFIX + "/")


class ViewerFiles(StaticFiles):
    """The built page, with the headers that keep it to its own origin."""

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        async def with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                raw = [(k.encode(), v.encode()) for k, v in SECURITY_HEADERS.items()]
                message["headers"] = [*message.get("headers", []), *raw]
            await send(message)

        await super().__call__(scope, receive, with_headers)


def install(app: FastAPI, static_dir: Path | None = None) -> None:
    """Serve the viewer from `static_dir` (default STATIC_DIR); without a build there, /viewer/
    says how to make it."""
    static_dir = static_dir or STATIC_DIR
    app.include_router(router)
    if (static_dir / "index.html").is_file():
        app.mount(PREFIX, ViewerFiles(directory=static_dir, html=True), name="viewer")
        return

    @app.get(PREFIX + "/{path:path}", include_in_schema=False)
    def not_built(path: str) -> None:
        raise ViewerNotBuilt(
            "the viewer's assets are not built into this installation: run "
            "`make viewer` (it needs Node.js and npm), or use an image or wheel built with them"
        )
