"""Remembered answers (index/idempotency.py): replays, reuse, expiry, the bound, concurrency."""

import threading
import time

import pytest

from index import idempotency
from index.idempotency import Answer, AnswerStore, KeyReused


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
