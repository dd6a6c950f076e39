"""Queries that name no category: each category is searched, and the one whose best model fits
the query best by the re-ranking's aligned Chamfer distance answers. That distance is in the
query's units, so categories of different scales compare; the descriptor distance, which the
re-ranking fuses in within a category, does not, and takes no part here."""

from dataclasses import dataclass

from index.store import CadIndex
from service.errors import Conflict, InvalidRequest, UnknownModel
from service.units import hits_to_caller


@dataclass(frozen=True)
class CategoryChoice:
    """The category given to a query that named none: the one whose best model fits it best by
    the re-ranking's aligned Chamfer distance (query units, so comparable across categories of
    different scales), with that distance, and the runner-up category with its own."""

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
    """Of [(category, its query features, its canonical hits, best first)], the one whose best
    hit has the lowest aligned Chamfer distance in the caller's units: (category, features,
    hits, CategoryChoice)."""
    scores = [hits_to_caller(hits[:1], cat.scale)[0].chamfer for cat, _, hits in ranked]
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
