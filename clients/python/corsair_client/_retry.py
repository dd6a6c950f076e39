"""The retry policy: which failures are worth another try, and how long to wait before it.

Retries are bounded by a deadline, not a count: a call retries its failures for up to
`deadline` seconds (DEFAULT_DEADLINE, 30 s) from its start, and `max_retries`, when set, bounds
their number as well (whichever runs out first ends the retrying). No wait runs past the
deadline: a backoff is cut short at it, and when the server's Retry-After asks for longer than
is left, no retry is made and the failure is raised at once.
Each try keeps its own `timeout`, so a call ends at most one try's timeout after the deadline.

Every endpoint is safe to retry. /retrieve and /register compute without side effects. POST
/models carries an Idempotency-Key, the same on every try of one call: a retry of an upload that
landed gets the first answer and writes nothing (so it never overwrites a newer upload of the
same cad_id). DELETE removes the model (a repeat whose first try landed answers 404
unknown_model).
"""

from __future__ import annotations

import random

DEFAULT_DEADLINE = 30.0  # seconds a call may spend retrying, from its start
DEFAULT_MAX_RETRIES: int | None = None  # no count of its own: the deadline bounds the retries
INITIAL_RETRY_DELAY = 0.5  # seconds before the first retry; doubled before each next one
MAX_RETRY_DELAY = 8.0  # seconds, the cap of the doubling
MAX_RETRY_AFTER = 60.0  # seconds; a longer Retry-After is ignored in favour of the backoff
# Jitter, so that a wave of clients refused together does not come back together: a backoff
# delay is scaled by a random factor in [1 - JITTER, 1], a Retry-After by one in [1, 1 + JITTER]
# (never earlier than the server asked).
JITTER = 0.25

# 408 request timeout, 429 too many requests; and 5xx. Not 409: corsair's conflict (a cad_id in
# several categories) is a property of the request, so a retry can only repeat it. Nor 413: a
# body or cloud over the server's limit stays over it (the clients refuse one before sending
# when they know the limits, from GET /version).
RETRY_STATUSES = frozenset({408, 429})


def should_retry(status_code: int) -> bool:
    """Whether an error answer is worth another try: 408, 429 and 5xx; never another 4xx."""
    return status_code in RETRY_STATUSES or status_code >= 500


def parse_retry_after(value: str | None) -> float | None:
    """Seconds from a Retry-After header, when it is a number in (0, MAX_RETRY_AFTER]."""
    try:
        seconds = float(value) if value is not None else None
    except ValueError:
        return None  # an HTTP date, or garbage: the service only sends seconds
    if seconds is None or not 0 < seconds <= MAX_RETRY_AFTER:
        return None
    return seconds


def retry_delay(retry: int, retry_after: str | None = None) -> tuple[float, float]:
    """Seconds to wait before retry number `retry` (0 for the first), and the least wait the
    server asked for (0 when it asked for none). The server's Retry-After when it gives a usable
    one, stretched by up to JITTER; else exponential backoff with jitter."""
    seconds = parse_retry_after(retry_after)
    if seconds is not None:
        return seconds * (1 + JITTER * random.random()), seconds
    backoff = min(INITIAL_RETRY_DELAY * 2**retry, MAX_RETRY_DELAY)
    return backoff * (1 - JITTER * random.random()), 0.0
