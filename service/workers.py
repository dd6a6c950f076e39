"""One request's independent pieces of work on more than one core.

A registration against top_k models is mostly independent pieces: the feature searches of each
(model, part), the RANSAC of each correspondence set, the short ICP of each verified pose. Their
inner loops are compiled without the GIL (service/jit.py) or are BLAS products, so threads run
them on separate cores; the Python between them is short.

Why not a plain ThreadPoolExecutor.map: the calling thread works too, and it never waits for a
helper that has not started. The helpers are shared by the requests running at once: a map asks
for helpers only while fewer maps than `threads` are running, so two requests at once on 2 cores
run one thread each, as they would without helpers (a third thread would only take turns with
them; docs/benchmarks.md, `python -m bench.ab`, has the throughput either way). A request that
finds the helpers busy does all of its items itself, in the time the loop would take, instead
of queueing behind another request. An item's answer does not depend on
which thread ran it or in what order (each carries its own random generator), so the answers
are the same for any number of threads (a test).
"""

import threading
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

T = TypeVar("T")
R = TypeVar("R")


class Workers:
    """`map(fn, items)`: [fn(x) for x in items], on up to `threads` threads (the caller's and
    threads - 1 helpers). `Workers.shared(n)`: the process's one instance for n threads, which
    the encoder and the registration engine share, so that their maps count together."""

    _shared: dict[int, "Workers"] = {}
    _shared_lock = threading.Lock()

    @classmethod
    def shared(cls, threads: int) -> "Workers":
        with cls._shared_lock:
            if threads not in cls._shared:
                cls._shared[threads] = cls(threads)
            return cls._shared[threads]

    def __init__(self, threads: int = 1):
        if threads < 1:
            raise ValueError(f"threads must be at least 1; got {threads}")
        self.threads = threads
        self._helpers = (
            ThreadPoolExecutor(threads - 1, thread_name_prefix="corsair-worker")
            if threads > 1
            else None
        )
        self._running = 0  # maps in progress, in any thread
        self._running_lock = threading.Lock()

    def run(self, tasks: Iterable[Callable[[], R]]) -> list[R]:
        """Each task() (functions of nothing), in order: map over the tasks."""
        return self.map(_call, tasks)

    def map(self, fn: Callable[[T], R], items: Iterable[T]) -> list[R]:
        """fn of each item, in order. When items raise, the first one's error is raised, after
        every item that was started has finished (none is left running)."""
        items = list(items)
        if self._helpers is None or len(items) < 2:
            return [fn(x) for x in items]
        results: list = [None] * len(items)
        errors: list[tuple[int, BaseException]] = []
        lock, finished = threading.Lock(), threading.Event()
        state = {"next": 0, "left": len(items)}

        def drain() -> None:
            while True:
                with lock:
                    i = state["next"]
                    if i >= len(items):
                        return
                    state["next"] = i + 1
                try:
                    results[i] = fn(items[i])
                except BaseException as exc:  # re-raised in the caller's thread
                    errors.append((i, exc))
                with lock:
                    state["left"] -= 1
                    if state["left"] == 0:
                        finished.set()

        with self._running_lock:
            self._running += 1
            helpers = min(self.threads - self._running, len(items) - 1)
        try:
            for _ in range(helpers):
                self._helpers.submit(drain)
            drain()
            finished.wait()  # only for items a helper took: the rest are done
        finally:
            with self._running_lock:
                self._running -= 1
        if errors:
            raise min(errors, key=lambda e: e[0])[1]
        return results


def _call(task: Callable[[], R]) -> R:
    return task()
