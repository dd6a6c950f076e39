"""Remembered answers (index/idempotency.py): replays, reuse, expiry, the bound, concurrency."""

import threading
import time

import psycopg
import pytest

from index import idempotency
from index.idempotency import Answer, AnswerStore, KeyReused
from index.migrate import migrate
from index.store import CadModel
from index.stores import PostgresStore


def _store(tmp_path, **kw):
    return AnswerStore(tmp_path / "answers", **{"ttl_s": 60.0, "max_keys": 100, **kw})


def test_a_replay_gets_the_first_answer_and_does_not_run_the_write(tmp_path):
    answers, runs = _store(tmp_path), []

    def write():
        runs.append(1)
        return Answer(201, b'{"n": %d}' % len(runs), {"ETag": '"c/a/1"'})

    first = answers.run("k", "h1", write)
    again = answers.run("k", "h1", write)
    assert first == (Answer(201, b'{"n": 1}', {"ETag": '"c/a/1"'}), False)
    assert again == (first[0], True) and len(runs) == 1
    with pytest.raises(KeyReused, match="'k' was already used for a different request"):
        answers.run("k", "h2", write)
    assert _store(tmp_path).run("k", "h1", write) == (first[0], True)  # another process


def test_errors_are_not_remembered(tmp_path):
    answers = _store(tmp_path)
    assert answers.run("k", "h", lambda: Answer(412, b"no")) == (Answer(412, b"no"), False)
    with pytest.raises(OSError):
        answers.run("k", "h", lambda: (_ for _ in ()).throw(OSError("disk")))
    assert answers.run("k", "h", lambda: Answer(200, b"ok"))[1] is False


def test_keys_expire_and_are_bounded_in_number(tmp_path, monkeypatch):
    now = [1000.0]
    monkeypatch.setattr(idempotency.time, "time", lambda: now[0])
    answers = _store(tmp_path, ttl_s=10.0, max_keys=3)
    answers.run("old", "h", lambda: Answer(200, b"1"))
    now[0] += 11
    assert answers.run("old", "h", lambda: Answer(200, b"2")) == (Answer(200, b"2"), False)
    for i in range(5):
        answers.run(f"k{i}", "h", lambda: Answer(200, b"x"))
        time.sleep(0.01)  # distinct mtimes
    assert len(list(answers.folder.glob("*.json"))) == 3
    assert answers.run("k4", "h", lambda: Answer(200, b"y"))[1] is True  # the newest stay


def test_a_second_request_with_the_key_waits_for_the_first(tmp_path):
    answers, started, runs, results = _store(tmp_path), threading.Event(), [], []

    def slow():
        runs.append(1)
        started.set()
        time.sleep(0.3)
        return Answer(201, b"first")

    first = threading.Thread(target=lambda: results.append(answers.run("k", "h", slow)))
    first.start()
    started.wait(5)
    results.append(_store(tmp_path).run("k", "h", slow))
    first.join(5)
    assert len(runs) == 1 and sorted(r[1] for r in results) == [False, True]


# The PostgreSQL store's remembered answers (index/stores.py PostgresStore.once).


@pytest.fixture
def postgres_catalog(db_url, small_index):
    migrate(small_index, db_url)
    return db_url


def _postgres_write(store, catalog, cad_id="chair-key"):
    """A write as the API's: the model upserted through the store; its answer names its
    version."""
    base = catalog.categories["chair"]
    model = base.get(base.cad_ids[0])
    twin = CadModel(cad_id, "chair", "test", model.xyz, model.local, model.global_)

    def write():
        out = store.upsert(twin, symmetry_classes=2, extractor=base.extractor,
                           scale=base.scale, if_match=None)  # fmt: skip
        return Answer(201, b'{"version": %d}' % out.model.version)

    return write


def test_a_write_that_committed_before_its_answer_is_not_written_again(postgres_catalog):
    """A replica that died after the write committed and before the answer did: the retry
    with the same key finds the write's own claim and writes nothing."""
    store = PostgresStore(postgres_catalog, ttl_s=60.0, max_keys=100)
    try:
        write = _postgres_write(store, store.load())
        store._writing.key = (store.WRITE_PREFIX + "k", "h")  # as once() sets it, then dies
        first = write()
        store._writing.key = None
        seq = store.catalog.last_seq()
        answer, replayed = store.once("k", "h", write)
        assert (answer, replayed) == (first, False)  # the same version: nothing new written
        assert store.catalog.last_seq() == seq
        assert store.once("k", "h", write) == (first, True)
    finally:
        store.close()


def test_postgres_answers_are_bounded_in_number(postgres_catalog, monkeypatch):
    monkeypatch.setattr(PostgresStore, "PRUNE_EVERY", 1)
    store = PostgresStore(postgres_catalog, ttl_s=60.0, max_keys=2)
    try:
        write = _postgres_write(store, store.load())
        for i in range(4):
            store.once(f"k{i}", "h", write)
        with psycopg.connect(postgres_catalog) as conn:
            keys = {r[0] for r in conn.execute("SELECT key FROM idempotency")}
        kept = {PostgresStore.ANSWER_PREFIX + k for k in ("k2", "k3")}
        assert keys == kept | {PostgresStore.WRITE_PREFIX + k for k in ("k2", "k3")}
    finally:
        store.close()
