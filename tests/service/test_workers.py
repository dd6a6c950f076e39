import threading
import time

import pytest

from service.workers import Workers


def test_map_returns_each_items_answer_in_order():
    for threads in (1, 2, 3):
        assert Workers(threads).map(lambda x: x * x, range(20)) == [x * x for x in range(20)]
        assert Workers(threads).map(str, []) == []
        assert Workers(threads).run([lambda: 1, lambda: 2, lambda: 3]) == [1, 2, 3]


def test_two_items_run_at_once_on_two_threads():
    # Each item waits until the other has started: only two threads at once get past it.
    both = threading.Barrier(2, timeout=10)
    assert Workers(2).map(lambda x: both.wait() is not None and x, ["a", "b"]) == ["a", "b"]


def test_the_first_items_error_is_raised_after_the_started_items_finish():
    finished = []

    def work(x):
        if x in (3, 5):
            raise ValueError(f"item {x}")
        time.sleep(0.01)
        finished.append(x)
        return x

    with pytest.raises(ValueError, match="item 3"):
        Workers(2).map(work, range(8))
    running = len(finished)
    time.sleep(0.05)
    assert len(finished) == running  # nothing was still running when map raised


def test_a_caller_that_finds_the_helper_busy_does_the_work_itself():
    workers, release = Workers(2), threading.Event()
    started = threading.Event()

    def hold(_):
        started.set()
        release.wait(10)

    other = threading.Thread(target=workers.map, args=(hold, [0, 1]))
    other.start()  # another request: its caller and the one helper both held
    assert started.wait(10)
    try:
        start = time.perf_counter()
        assert workers.map(lambda x: x + 1, range(5)) == [1, 2, 3, 4, 5]
        assert time.perf_counter() - start < 5  # did not wait for the held helper
    finally:
        release.set()
        other.join(10)


def test_a_map_inside_an_item_does_not_deadlock():
    workers = Workers(2)
    out = workers.map(lambda x: sum(workers.map(lambda y: x * y, range(4))), range(6))
    assert out == [6 * x for x in range(6)]


def test_at_least_one_thread():
    with pytest.raises(ValueError, match="threads must be at least 1; got 0"):
        Workers(0)


def test_shared_is_one_instance_per_thread_count():
    assert Workers.shared(2) is Workers.shared(2)
    assert Workers.shared(1) is not Workers.shared(2) and Workers.shared(3).threads == 3
