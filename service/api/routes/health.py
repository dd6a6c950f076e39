from fastapi import APIRouter

from service import __version__
from service.api.deps import PipelineDep
from service.api.schemas import Health

router = APIRouter(tags=["health"])


@router.get("/health", response_model=Health)
def health(pipeline: PipelineDep) -> Health:
    """200 once the index and the feature extractor are loaded (503 before)."""
    categories = pipeline.index.categories  # one snapshot
    return Health(
        status="ok",
        version=__version__,
        extractor=pipeline.extractors.default.name,
        extractors={name: pipeline.extractor_for(name).name for name in categories},
        categories={name: len(cat) for name, cat in categories.items()},
    )
