"""The FastAPI application: app, error handlers, routers. Heavy resources load in the lifespan."""

import asyncio
import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI

from service import __version__
from service.api import errors, middleware
from service.api.body import install_openapi
from service.api.routes import docs, health, models, ops, points, register, retrieve, viewer
from service.malloc import keep_freed_memory
from service.pipeline import Pipeline
from service.reload import IndexWatcher
from service.settings import Settings

log = logging.getLogger(__name__)


def create_app(settings: Settings | None = None, pipeline: Pipeline | None = None) -> FastAPI:
    """The app; it loads `settings.index_dir` at start-up unless a ready pipeline is given."""

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        keep_freed_memory()  # a request's arrays reuse the last one's pages (service/malloc.py)
        app.state.pipeline = pipeline or Pipeline.from_settings(app_settings)
        cats = {k: len(v) for k, v in app.state.pipeline.index.categories.items()}
        log.info("corsair ready: %s", cats)
        config = app.state.pipeline.settings
        watcher = None
        if config.reload_interval_s > 0:
            watcher = IndexWatcher(app.state.pipeline, config.index_dir, config.reload_interval_s)
            task = asyncio.create_task(watcher.run())
        yield
        if watcher is not None:
            task.cancel()
        app.state.pipeline = None

    app_settings = settings or (pipeline.settings if pipeline else Settings())
    # The documentation routes are routes/docs.py's, which CORSAIR_PROTECT=all can guard.
    app = FastAPI(
        title="corsair", version=__version__, lifespan=lifespan,
        openapi_url=None, docs_url=None, redoc_url=None,
    )  # fmt: skip
    app.state.settings = app_settings  # what the key checks and the middleware read
    errors.install(app)
    middleware.install(app, app_settings)
    for module in (health, retrieve, register, models, points, ops, docs):
        app.include_router(module.router)
    viewer.install(app)
    install_openapi(app)
    return app
