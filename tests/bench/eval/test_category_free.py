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


def test_the_database_left_out_scores_every_shape_by_every_score():
    from bench.eval.category_free import SCORES, database_loo

    rows = database_loo(None, database=4, seed=0)
    assert len(rows) == 4  # full and partial, chairs and tables
    for row in rows.values():
        assert row["n"] == 4 and set(row) == {"n", *SCORES}
        assert all(0 <= row[k] <= 100 for k in SCORES)
