"""Dependency aliases for the routes."""

from typing import Annotated

from fastapi import Depends, Request

from service.errors import NotReady
from service.pipeline import Pipeline


def get_pipeline(request: Request) -> Pipeline:
    pipeline = getattr(request.app.state, "pipeline", None)
    if pipeline is None:
        raise NotReady("the service is still loading its index")
    return pipeline


PipelineDep = Annotated[Pipeline, Depends(get_pipeline)]
