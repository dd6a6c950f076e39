"""The demo catalog: procedural chairs and tables (model/shapes), encoded as the service encodes
any category (service/catalog.py). `corsair index demo` writes it; the tests and the benchmarks
build theirs with it too."""

from tqdm import tqdm

from index.store import CategoryData
from model.shapes import generate
from service.catalog import encode_models
from service.features.base import FeatureExtractor

CAD_POINTS = 5_000  # points sampled on each generated model


def demo_id(category: str, i: int) -> str:
    """The cad_id of the demo catalog's model i: the shape `generate(category, seed + i)`."""
    return f"demo-{category}-{i:04d}"


def build_generated(
    category: str,
    count: int,
    extractor: FeatureExtractor,
    symmetry_classes: int,
    seed: int = 0,
    n_points: int = CAD_POINTS,
    progress: bool = True,
) -> CategoryData:
    """A category of `count` procedural shapes, ids demo-<category>-0000..."""
    items = []
    for i in tqdm(range(count), desc=f"generating {category}", disable=not progress):
        shape = generate(category, seed + i)
        source = f"generated:{category}:seed={seed + i}:{shape.style}"
        items.append((demo_id(category, i), source, shape.sample(n_points, seed=seed + i)))
    return encode_models(category, items, extractor, symmetry_classes)
