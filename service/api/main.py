"""The FastAPI application: app, error handlers, routers. Heavy resources load in the lifespan."""

import asyncio
import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI
from starlette.concurrency import run_in_threadpool

from index.stores import FolderStore, open_store
from service import __version__
from service.api import errors, middleware
from service.api.body import install_openapi
from service.api.routes import docs, health, models, ops, points, register, retrieve, viewer
from service.library import CadLibrary
from service.malloc import keep_freed_memory
from service.pipeline import Pipeline
from service.reload import ChangeFollower, IndexWatcher
from service.settings import Settings

log = logging.getLogger(__name__)


def create_app(settings: Settings | None = None, pipeline: Pipeline | None = None) -> FastAPI:
    """The app; it loads the catalog (`settings.catalog_location`) at start-up unless a ready
    pipeline is given, and keeps it in step with the writes of other replicas."""

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        keep_freed_memory()  # a request's arrays reuse the last one's pages (service/malloc.py)
        served = pipeline or Pipeline.from_settings(app_settings)
        config = served.settings
        # The catalog's store (index/stores.py): the index folder, or PostgreSQL.
        store = open_store(
            config.catalog_location,
            ttl_s=config.idempotency.ttl_s,
            max_keys=config.idempotency.max_keys,
        )
        library = CadLibrary(served, store)
        app.state.pipeline, app.state.library = served, library
        cats = {k: len(v) for k, v in served.index.categories.items()}
        log.info("corsair ready: %s", cats)
        task = follower = None
        if config.reload_interval_s > 0 and isinstance(store, FolderStore):
            watcher = IndexWatcher(served, store, config.reload_interval_s)
            task = asyncio.create_task(watcher.run())
        elif config.reload_interval_s > 0:
            seen = served.index.seq  # the seq it was loaded at: catch up from there
            retry = config.reload_interval_s
            follower = ChangeFollower(store, library.deltas, seen, retry).start()
        yield
        if task is not None:
            task.cancel()
        if follower is not None:
            await run_in_threadpool(follower.stop)
        app.state.pipeline = app.state.library = None
        store.close()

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
