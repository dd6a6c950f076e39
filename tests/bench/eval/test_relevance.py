"""bench.eval.relevance: oracle rankings of the true shapes against each relevance definition."""

import numpy as np

from bench.eval import metrics
from bench.eval.relevance import oracle_rankings, precision
from model.shapes import generate


def test_an_oracle_of_the_same_placement_finds_the_relevant_set_and_another_placement_may_not():
    rng = np.random.default_rng(3)
    shapes = [generate("chair", s).sample(600, seed=s) for s in range(12)]
    # shape files that put each shape somewhere else: as placed, the Chamfer mostly measures that
    placed = [x + rng.uniform(-0.3, 0.3, size=3) for x in shapes]
    queries, database = placed[:2], placed[2:]
    centred = metrics.chamfer_matrix(queries, database, centred=True)
    as_placed = metrics.chamfer_matrix(queries, database)
    rankings = oracle_rankings(queries, database)
    at_centroids, against_placed = precision(rankings, centred), precision(rankings, as_placed)
    assert at_centroids["centroids"] == 100.0
    assert against_placed["as placed, resampled"] == 100.0
    assert against_placed["centroids"] < 100.0
