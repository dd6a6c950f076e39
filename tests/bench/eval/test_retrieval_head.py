"""bench.eval.retrieval_head on a few real shapes: views cached, a head fitted on the database
alone, every method scored on the eval's cases. Needs ../shared/data (present in CI)."""

from pathlib import Path

import pytest

pytest.importorskip("torch")

from bench.eval.data import SHAPENET_PC15K, CategorySplit, load_folder  # noqa: E402

pytestmark = pytest.mark.skipif(
    not SHAPENET_PC15K.is_dir(), reason=f"needs the ShapeNet PC15k shapes at {SHAPENET_PC15K}"
)


def test_a_head_fitted_on_six_database_chairs_is_scored_against_every_method(tmp_path: Path):
    from bench.eval.d2 import D2Retrieval
    from bench.eval.database import fresh_index
    from bench.eval.retrieval_head import (
        METHODS,
        category_data,
        foreign_catalog,
        markdown,
        score_queries,
    )
    from model.embedding.fit import FitConfig, fit
    from service.factories import get_engine, get_extractors
    from service.pipeline import Pipeline
    from service.settings import Settings

    chairs = next(
        s for s in load_folder(SHAPENET_PC15K, 50, 20, "assumed") if s.category == "chair"
    )
    split = CategorySplit("chair", chairs.database[:6], chairs.queries[:3])
    encoder, views, cd_db, cd_q = category_data(split, 0, 1, 1, tmp_path)
    assert views.features.shape == (6, 3, encoder.dim) and cd_q.shape == (3, 6)
    again = category_data(split, 0, 1, 1, tmp_path)[1]  # from the cache
    assert (again.features == views.features).all()
    head, _ = fit(views, cd_db, config=FitConfig(steps=20, anchors=8))
    settings = Settings()
    extractors = get_extractors(settings)
    pipeline = Pipeline(fresh_index([split], extractors, settings), extractors,
                        get_engine(settings), settings)  # fmt: skip
    catalog = head.embed(views.features[:, 0])
    scores = score_queries(split, 0, [0], 1, head, encoder, catalog, cd_q, pipeline,
                           D2Retrieval.build([split]))  # fmt: skip
    assert {k.split("|")[2] for k in scores} == set(METHODS)
    assert all(len(v) == 3 and all(0 <= p <= 1 for p in v) for v in scores.values())
    pct = {k: 100.0 * sum(v) / len(v) for k, v in scores.items()}
    result = {"seeds": [0], "categories": {"chair": {"precision_at_m_pct": pct}}}
    assert "| 0 | chair | partial |" in markdown(result)
    # The 3 unseen query shapes as a catalog: each against the other 2 (M = 1).
    scale = pipeline.category("chair").scale
    foreign = foreign_catalog(split, 0, [0], 1, head, encoder, scale, cd_q)
    assert set(foreign) == {f"0|{k}|{m}" for k in ("full", "partial")
                            for m in ("new", "served-desc", "fused", "d2")}  # fmt: skip
    assert all(0 <= p <= 100 for p in foreign.values())
