"""catalog_create_race: both replicas create one new category at once: 2xx or 409, never a 500."""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor

from bench.drill.catalog.common import (
    Ack,
    Catalog,
    common_problems,
    figures,
    http_client,
    missing_acks,
    model_body,
    serving,
    until_consistent,
    upload,
)
from bench.drill.server import Server
from bench.drill.traffic import Outcome


def create_race_drill(catalog: Catalog, rounds: int = 5, per_replica: int = 2,
                      servers: list[Server] | None = None) -> dict:  # fmt: skip
    """`rounds` new categories, each created by `per_replica` uploads on each replica released
    at once (a barrier); in odd rounds they all write one cad_id. Every answer must be a 2xx or
    a 409; of the 2xx answers of a round exactly one says category_created."""
    outcomes: list[Outcome] = []
    acks: list[Ack] = []
    wrong_creators = 0
    n = 2 * per_replica
    with serving(catalog, "race", servers) as servers, ThreadPoolExecutor(n) as pool:
        clients = [http_client(s.url) for s in servers]
        for round_ in range(rounds):
            category, barrier = f"race-{round_}", threading.Barrier(n)

            def create(i: int, category=category, barrier=barrier, round_=round_):
                cad_id = category if round_ % 2 else f"{category}-{i}"
                body = model_body(cad_id, seed=7, category=category)
                barrier.wait()
                return upload(clients[i % 2], body, i % 2)

            answers = list(pool.map(create, range(n)))
            outcomes += [o for tries, _ in answers for o in tries]
            acks += [a for _, a in answers if a]
            created = [o.body["category_created"] for tries, _ in answers for o in tries
                       if o.accepted]  # fmt: skip
            wrong_creators += bool(created) and sum(created) != 1
        categories = [f"race-{k}" for k in range(rounds)]
        consistent = until_consistent(servers, catalog.url, categories)
        lost = missing_acks(acks, servers, catalog.url)
        for c in clients:
            c.close()
    r = {
        "drill": "catalog_create_race",
        "rounds": rounds,
        "at_once": n,
        "conflicts": sum(o.status == 409 for o in outcomes),
        "rounds_without_one_creator": wrong_creators,
        "consistent_after_s": consistent,
        **figures(outcomes, lost, allowed=(409,)),
    }
    r["problems"] = common_problems(r)
    r["problems"] += [f"{r['rounds_without_one_creator']} rounds where not exactly one answer "
                      "said category_created"] if wrong_creators else []  # fmt: skip
    return r


# -- the report --------------------------------------------------------------------------------
