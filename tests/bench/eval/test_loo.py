import pytest

from bench.eval.loo import KINDS, _variant, markdown, study


def test_leave_one_out_scores_every_variant_category_and_kind_without_the_query_itself():
    # Generated shapes: each one in turn is the query against the 5 others (M = 1 of 5).
    result = study(None, [{"rerank_pool": 0}, {}], database=6, draws=1)
    rows = result["rows"]
    assert len(rows) == 3 * 2 * 2  # (D2 + 2 variants) x categories x kinds
    assert {r["query"] for r in rows} == set(KINDS)
    assert all(r["queries"] == 6 and 0 <= r["precision_at_m_pct"] <= 100 for r in rows)
    text = markdown(result)
    assert "| rerank_pool=0 | chair | full shape, random pose |" in text
    assert "| defaults | table | partial noisy view, random pose |" in text
    assert "| D2 | chair | full shape, random pose |" in text


def test_variants_parse_as_json_values():
    assert _variant("rerank_pool=0,rerank_descriptor_weight=0.5") == {
        "rerank_pool": 0,
        "rerank_descriptor_weight": 0.5,
    }
    assert _variant("") == {}
    with pytest.raises(ValueError):
        _variant("rerank_pool=zero")


def test_with_gravity_every_retrieval_gets_its_querys_up(monkeypatch):
    from service.pipeline import Pipeline

    seen = []
    original = Pipeline.retrieve

    def spy(self, points, category, k=None, candidates=None, up=None):
        seen.append(up)
        return original(self, points, category, k, candidates, up)

    monkeypatch.setattr(Pipeline, "retrieve", spy)
    result = study(None, [{}], database=4, draws=1, gravity=True)
    assert result["gravity"] is True and len(seen) == 2 * 4 * 2  # categories x shapes x kinds
    assert all(abs(float((u**2).sum()) - 1.0) < 1e-9 for u in seen)
