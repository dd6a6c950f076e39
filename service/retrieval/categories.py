"""Queries that name no category: each category is searched, and the one whose NEIGHBOURS best
models fit the query best, by the mean of their aligned Chamfer distances from the re-ranking,
answers. That distance is in the query's units, so categories of different scales compare; the
descriptor distance, which the re-ranking fuses in within a category, does not, and takes no
part here.

A few neighbours rather than the single nearest: one model of the wrong category can resemble
the query (a stool among the chairs of a table catalog), a category's few nearest less often.
Chosen on the database shapes left out one at a time, not on the held-out queries
(`python -m bench.eval.category_free --database-loo`): right for 98 / 92% of full chairs /
tables and 62 / 92% of their partial views, against 92 / 88% and 60 / 92% by the nearest alone."""

from dataclasses import dataclass

from index.store import CadIndex
from service.errors import Conflict, InvalidRequest, UnknownModel
from service.units import hits_to_caller

NEIGHBOURS = 3  # a category's best models whose aligned Chamfer distances are averaged


@dataclass(frozen=True)
class CategoryChoice:
    """The category given to a query that named none: the one whose NEIGHBOURS best models fit
    it best, by the mean of their aligned Chamfer distances (query units, so comparable across
    categories of different scales), with that mean, and the runner-up category with its own."""

    chamfer: float
    runner_up: str | None = None
    runner_up_chamfer: float | None = None


def no_category_needs_reranking(candidates: list[str] | None, reranking: bool) -> None:
    """Refuse what a request without a category cannot mean."""
    if candidates is not None:
        raise InvalidRequest("candidates are cad_ids of one category: give its category too")
    if not reranking:
        raise InvalidRequest(
            "without a category, categories are compared by the re-ranking's aligned "
            "Chamfer distance, and re-ranking is off (retrieval.rerank_pool=0); give a "
            "category"
        )


def choose_category(ranked):
    """Of [(category, its query features, its canonical hits, best first)], the one whose first
    NEIGHBOURS hits have the lowest mean aligned Chamfer distance in the caller's units:
    (category, features, hits, CategoryChoice)."""
    scores = [
        _mean_chamfer(hits_to_caller(hits[:NEIGHBOURS], cat.scale)) for cat, _, hits in ranked
    ]
    order = sorted(range(len(ranked)), key=lambda i: scores[i])
    best, rest = order[0], order[1:]
    runner_up = ranked[rest[0]][0].category if rest else None
    choice = CategoryChoice(scores[best], runner_up, scores[rest[0]] if rest else None)
    cat, query, hits = ranked[best]
    return cat, query, hits, choice


def category_of(cad_id: str, index: CadIndex) -> str:
    """The one category of `index` that holds cad_id."""
    holding = sorted(name for name, cat in index.categories.items() if cad_id in cat)
    if not holding:
        raise UnknownModel(f"cad_id {cad_id!r} is in no category of the index")
    if len(holding) > 1:
        raise Conflict(
            f"cad_id {cad_id!r} is in several categories ({', '.join(holding)}); give its category"
        )
    return holding[0]


def _mean_chamfer(hits) -> float:
    return sum(h.chamfer for h in hits) / len(hits)
