"""The admission queue on its own (service/api/middleware/admission.py), with a stand-in app
whose requests finish when the test says: oldest-first admission, displacement by a retried
request that waited longer, a Retry-After from the queue's state, and the queue's gauges."""

import asyncio
import json

import pytest

from service.api.metrics import Metrics
from service.api.middleware.admission import ConcurrencyLimit
from service.settings import LimitSettings


class Heavy:
    """An ASGI app whose requests run until their name's event is set; `started` in order."""

    def __init__(self) -> None:
        self.started: list[str] = []
        self.finish: dict[str, asyncio.Event] = {}

    async def __call__(self, scope, receive, send) -> None:
        name = scope["name"]
        self.started.append(name)
        await self.finish.setdefault(name, asyncio.Event()).wait()
        await send({"type": "http.response.start", "status": 200, "headers": []})
        await send({"type": "http.response.body", "body": b"{}"})

    def release(self, name: str) -> None:
        self.finish.setdefault(name, asyncio.Event()).set()


def _limit(app, **limits):
    metrics = Metrics()
    return ConcurrencyLimit(app, LimitSettings(**limits), metrics), metrics


async def _call(limit, name, waited=None):
    """(status, headers, body) of one POST /register through `limit`."""
    headers = [] if waited is None else [(b"x-corsair-waited", str(waited).encode())]
    scope = {"type": "http", "method": "POST", "path": "/register", "headers": headers,
             "name": name}  # fmt: skip
    sent = []

    async def receive():
        return {"type": "http.request", "body": b"", "more_body": False}

    async def send(message):
        sent.append(message)

    await limit(scope, receive, send)
    start = sent[0]
    body = b"".join(m.get("body", b"") for m in sent[1:])
    return start["status"], dict(start["headers"]), json.loads(body)


async def _settle():
    for _ in range(5):
        await asyncio.sleep(0)


def _gauge(metrics, name):
    return metrics.registry.get_sample_value(name)


def test_waiters_are_admitted_in_arrival_order():
    async def main():
        app = Heavy()
        limit, metrics = _limit(app, max_concurrent=1, max_queued=4)
        tasks = []
        for name in "abcde":
            tasks.append(asyncio.create_task(_call(limit, name)))
            await _settle()
        assert app.started == ["a"]
        assert _gauge(metrics, "corsair_admission_queue_depth") == 4
        assert _gauge(metrics, "corsair_admission_running") == 1
        for name in "abcde":
            app.release(name)
            await _settle()
        assert [(await t)[0] for t in tasks] == [200] * 5
        assert app.started == list("abcde")
        assert _gauge(metrics, "corsair_admission_queue_depth") == 0
        assert _gauge(metrics, "corsair_admission_running") == 0

    asyncio.run(main())


def test_a_retried_request_displaces_a_younger_waiter_when_the_queue_is_full():
    async def main():
        app = Heavy()
        limit, metrics = _limit(app, max_concurrent=1, max_queued=1)
        running = asyncio.create_task(_call(limit, "running"))
        await _settle()
        fresh = asyncio.create_task(_call(limit, "fresh"))
        await _settle()
        # A newcomer that has not waited is refused: the queue is full.
        status, headers, body = await _call(limit, "late")
        assert status == 503 and body["error"]["type"] == "overloaded" and headers[b"retry-after"]
        # One that has been retrying for 5 s takes the fresh one's place, which is sent away.
        older = asyncio.create_task(_call(limit, "older", waited=5.0))
        status, headers, body = await fresh
        assert status == 503 and body["error"]["type"] == "overloaded"
        assert int(headers[b"retry-after"]) >= 1
        app.release("running")
        app.release("older")
        assert (await running)[0] == (await older)[0] == 200
        assert app.started == ["running", "older"]
        samples = {r: metrics.registry.get_sample_value("corsair_rejections_total", {"reason": r})
                   for r in ("overloaded", "displaced")}  # fmt: skip
        assert samples == {"overloaded": 1, "displaced": 1}

    asyncio.run(main())


@pytest.mark.parametrize("waited", ["nan", "-3", "junk", "1e9"])
def test_a_bad_waited_header_counts_as_none_or_is_capped(waited):
    async def main():
        app = Heavy()
        limit, _ = _limit(app, max_concurrent=1, max_queued=1)
        running = asyncio.create_task(_call(limit, "running"))
        await _settle()
        fresh = asyncio.create_task(_call(limit, "fresh"))
        await _settle()
        other = asyncio.create_task(_call(limit, "other", waited=waited))
        await _settle()
        displaced = fresh.done()
        app.release("running")
        app.release("fresh")
        app.release("other")
        await asyncio.gather(running, fresh, other)
        return displaced

    assert asyncio.run(main()) is (waited == "1e9")  # capped at MAX_WAITED_S, still older


def test_retry_after_is_the_time_the_work_ahead_needs_to_drain():
    async def main():
        app = Heavy()
        limit, _ = _limit(app, max_concurrent=2, max_queued=4, retry_after_s=1,
                          retry_after_max_s=30)  # fmt: skip
        assert limit.retry_after() == 1  # nothing served yet: the minimum
        for seconds in (0.5, 0.6, 0.7, 100.0, 0.6):  # one outlier: the median ignores it
            limit._note_service(seconds)
        tasks = [asyncio.create_task(_call(limit, f"r{i}")) for i in range(6)]
        await _settle()
        # 6 running or queued x 0.6 s median / 2 slots = 1.8 s: 2 s.
        status, headers, body = await _call(limit, "refused")
        assert status == 503 and headers[b"retry-after"] == b"2"
        assert "(2 requests running, 4 queued); retry after 2 s" in body["error"]["message"]
        for seconds in [20.0] * 10:  # slower now: 6 x 20 / 2 = 60 s, clamped to 30
            limit._note_service(seconds)
        assert limit.retry_after() == 30
        for i in range(6):
            app.release(f"r{i}")
        await asyncio.gather(*tasks)
        assert limit.admitted == 0 and limit.retry_after() == 1  # nothing ahead: the minimum

    asyncio.run(main())


def test_the_service_window_is_bounded():
    limit, _ = _limit(Heavy())
    for i in range(1000):
        limit._note_service(float(i))
    assert len(limit._service_s) == 64 and limit._median_s == pytest.approx(967.5)


def test_a_cancelled_waiter_leaves_the_queue():
    async def main():
        app = Heavy()
        limit, metrics = _limit(app, max_concurrent=1, max_queued=2)
        running = asyncio.create_task(_call(limit, "running"))
        await _settle()
        gone = asyncio.create_task(_call(limit, "gone"))
        last = asyncio.create_task(_call(limit, "last"))
        await _settle()
        gone.cancel()
        await _settle()
        assert _gauge(metrics, "corsair_admission_queue_depth") == 1
        app.release("running")
        app.release("last")
        assert (await running)[0] == (await last)[0] == 200
        assert app.started == ["running", "last"] and limit.admitted == 0

    asyncio.run(main())
