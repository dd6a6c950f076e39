"""bench/eval/scale.py on generated shapes: every case runs in the four conditions, each scored."""

from bench.eval.scale import CONDITIONS, markdown, run


def test_every_case_is_registered_scaled_and_unscaled_fixed_and_estimated():
    result = run(None, queries=1, database=4, draws=1, seed=0)
    groups = {(r["table"], r["cad_role"], r["category"]) for r in result["rows"]}
    assert len(groups) == 6  # Table I, Table II's two models; chairs and tables
    for r in result["rows"]:
        assert r["n"] == 1
        for size, mode in CONDITIONS:
            name = f"{size}_{mode}"
            assert 0 <= r[f"{name}_rre_le_5_pct"] <= r[f"{name}_rre_le_15_pct"] <= 100
            assert r[f"{name}_median_ms"] > 0
        for size in ("unscaled", "scaled"):
            assert 0 <= r[f"{size}_estimate_scale_error_median_pct"] < 100
    assert "| scaled estimate |" in markdown(result)
