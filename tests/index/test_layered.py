"""Layered (index/layered.py) behaves as a dict, order included, through any sequence of
copies, replacements, additions and removals, and leaves the snapshots it was copied from as
they were."""

import random

import pytest

from index.layered import Layered


def _same(layered: Layered, ref: dict) -> None:
    assert list(layered.items()) == list(ref.items())
    assert len(layered) == len(ref)
    for key in ref:
        assert key in layered and layered[key] == ref[key] and layered.get(key) == ref[key]


@pytest.mark.parametrize("seed", range(5))
def test_it_is_the_dict_it_stands_for_through_copies(seed):
    rng = random.Random(seed)
    ref = {f"k{i}": i for i in range(rng.choice([1, 10, 200]))}
    layered = Layered(ref)
    history = [(layered, dict(ref))]
    for step in range(600):
        layered, ref = layered.copy(), dict(ref)
        op, key = rng.random(), f"k{rng.randrange(300)}"
        if op < 0.4 and ref:  # replace in place
            key = rng.choice(list(ref))
            layered[key] = ref[key] = -step
        elif op < 0.7 and ref:  # remove
            key = rng.choice(list(ref))
            del layered[key]
            del ref[key]
        elif key not in ref:  # add (perhaps again, after a removal)
            layered[key] = ref[key] = step
        history.append((layered, dict(ref)))
        _same(layered, ref)
    for old, expected in history[::37]:  # each snapshot kept what it had
        _same(old, expected)
    assert "nope" not in layered and layered.get("nope") is None
    with pytest.raises(KeyError):
        layered["nope"]
    with pytest.raises(KeyError):
        del layered["nope"]


def test_pop_returns_and_removes():
    layered = Layered({"a": 1, "b": 2})
    assert layered.pop("a") == 1 and list(layered) == ["b"]
