"""CategoryIndex deltas (index/store.py): with_model / without give a new snapshot that shares
the FAISS rows, and leave every older snapshot answering exactly as before."""

import threading

import numpy as np
import pytest

from index.store import CadModel, CategoryData, CategoryIndex


def _model(cad_id, seed, dim=8):
    rng = np.random.default_rng(seed)
    return CadModel(
        cad_id, "chair", "src", rng.normal(size=(5, 3)).astype(np.float32),
        rng.normal(size=(5, 4)).astype(np.float32), rng.normal(size=dim).astype(np.float32),
    )  # fmt: skip


def _brute(cat: CategoryIndex, q: np.ndarray, k: int):
    """What a freshly built index of the same models answers."""
    return CategoryIndex(cat.data).search(q, k)


@pytest.fixture
def base():
    return CategoryIndex(CategoryData("chair", 2, {}, tuple(_model(f"m{i}", i) for i in range(6))))


def test_a_delta_leaves_the_old_snapshot_as_it_was(base):
    q = base.get("m3").global_
    before = base.search(q, 6)
    replaced = base.with_model(_model("m3", 99))
    added = replaced.with_model(_model("new", 3))  # m3's old descriptor, under another id
    removed = added.without("m0")
    assert base.search(q, 6) == before and base.cad_ids == [f"m{i}" for i in range(6)]
    assert added.search(q, 1)[0] == ("new", 0.0)
    assert removed.cad_ids == ["m1", "m2", "m3", "m4", "m5", "new"]
    for cat in (replaced, added, removed):
        assert cat.search(q, 7) == _brute(cat, q, 7)
    assert removed.search(q, 7) == [hit for hit in added.search(q, 7) if hit[0] != "m0"]
    assert base._rows is removed._rows  # shared rows: one appended per delta


def test_two_deltas_of_one_snapshot_do_not_see_each_other(base):
    a, b = base.with_model(_model("a", 10)), base.with_model(_model("b", 11))
    assert "b" not in a and "a" not in b
    assert {h[0] for h in a.search(a.get("a").global_, 10)} == set(base.cad_ids) | {"a"}
    assert {h[0] for h in b.search(b.get("b").global_, 10)} == set(base.cad_ids) | {"b"}


def test_the_last_model_removed_is_none_and_an_absent_one_a_keyerror(base):
    one = CategoryIndex(CategoryData("chair", 2, {}, (_model("x", 1),)))
    assert one.without("x") is None
    with pytest.raises(KeyError, match="'nope'"):
        base.without("nope")
    with pytest.raises(ValueError, match="other sizes"):
        base.with_model(_model("wide", 1, dim=16))


def test_many_replacements_compact_the_rows_and_keep_the_answers(base):
    cat = base
    for i in range(300):
        cat = cat.with_model(_model(f"m{i % 6}", 1000 + i))
    assert len(cat) == 6 and cat._rows.faiss.ntotal <= 2 * 6 + 64 + 1
    q = _model("q", 5).global_
    assert cat.search(q, 6) == _brute(cat, q, 6)


def test_searches_during_deltas_answer_from_their_own_snapshot(base):
    q = base.get("m2").global_
    expected = base.search(q, 6)
    stop, errors = threading.Event(), []

    def search():
        while not stop.is_set():
            if base.search(q, 6) != expected:
                errors.append("changed")

    thread = threading.Thread(target=search)
    thread.start()
    cat = base
    for i in range(500):
        cat = cat.with_model(_model(f"n{i}", i)).without(f"n{i}")
    stop.set()
    thread.join()
    assert not errors
