"""bench/eval/category_free.py on generated shapes: every case is counted, both modes scored."""

from bench.eval.category_free import markdown, run


def test_every_case_is_registered_with_and_without_its_category():
    result = run(None, queries=1, database=4, draws=1, seed=0)
    kinds = {(r["kind"], r["category"]) for r in result["rows"]}
    assert {c for _, c in kinds} == {"chair", "table"} and len(kinds) == 4
    for r in result["rows"]:
        assert r["n"] == 1 and 0 <= r["right_category_pct"] <= 100
        for mode in ("named", "free"):
            assert r[f"{mode}_rre_le_5_pct"] <= r[f"{mode}_rre_le_15_pct"] <= 100
            assert r[f"{mode}_median_ms"] > 0
        # A wrong category counts as a wrong pose: without it, never more right than named.
        if r["right_category_pct"] == 100:
            assert r["free_rre_le_15_pct"] == r["named_rre_le_15_pct"]
    assert "| right category |" in markdown(result)
