import numpy as np
import pytest

from service.registration.matching import knn, knn_with_distances, merge_nearest, nn_k_pairs


def brute_force_knn(query, base, k):
    dist = ((query[:, None, :] - base[None, :, :]) ** 2).sum(axis=-1)
    return np.argsort(dist, axis=1, kind="stable")[:, : min(k, len(base))]


@pytest.mark.parametrize(
    "n, m, k",
    [(1, 1, 1), (7, 3, 5), (50, 8, 5), (50, 41, 5), (200, 1126, 5), (64, 300, 12), (5, 17, 3)],
)
def test_knn_is_exact_and_nearest_first(n, m, k):
    rng = np.random.default_rng([n, m, k])
    query = rng.normal(size=(n, 32)).astype(np.float32)
    base = rng.normal(size=(m, 32)).astype(np.float32)
    got = knn(query, base, k)
    assert got.shape == (n, min(k, m)) and got.dtype == np.int64
    np.testing.assert_array_equal(got, brute_force_knn(query, base, k))


def test_knn_breaks_ties_by_the_lower_index_and_returns_the_ordering_distances():
    """Duplicate CAD features (repeated points of a model) are equally near: the lower index
    comes first, as a stable sort of the distances puts it."""
    rng = np.random.default_rng(0)
    base = rng.normal(size=(400, 8)).astype(np.float32)
    base[[7, 150, 399]] = base[300]  # four copies of one feature
    query = base[[300, 5]] + rng.normal(0, 1e-3, size=(2, 8)).astype(np.float32)
    idx, dist = knn_with_distances(query, base, 5)
    assert idx[0, :4].tolist() == [7, 150, 300, 399]
    np.testing.assert_array_equal(idx, brute_force_knn(query, base, 5))
    expected = (base[idx] ** 2).sum(axis=-1) - 2 * np.einsum("nc,nkc->nk", query, base[idx])
    np.testing.assert_allclose(dist, expected, rtol=1e-5, atol=1e-5)
    assert (np.diff(dist, axis=1) >= 0).all()


def test_nn_k_pairs_index_the_full_arrays():
    rng = np.random.default_rng(1)
    query, cad = rng.normal(size=(30, 16)), rng.normal(size=(40, 16))
    q_sub, c_sub = np.arange(0, 30, 3), np.arange(1, 40, 2)
    pairs = nn_k_pairs(query, cad, 4, q_sub, c_sub)
    assert pairs.shape == (len(q_sub) * 4, 2)
    expected = c_sub[brute_force_knn(query[q_sub], cad[c_sub], 4)]
    np.testing.assert_array_equal(pairs[:, 0], np.repeat(q_sub, 4))
    np.testing.assert_array_equal(pairs[:, 1], expected.ravel())
    assert nn_k_pairs(query, cad, 4, np.zeros(0, np.int64)).shape == (0, 2)


def test_knn_of_a_query_larger_than_one_block_of_rows(monkeypatch):
    """A huge query is matched in blocks of rows (bounded memory), with the same answer."""
    import service.registration.matching as matching

    rng = np.random.default_rng(2)
    query = rng.normal(size=(301, 16)).astype(np.float32)
    base = rng.normal(size=(90, 16)).astype(np.float32)
    whole = knn(query, base, 5)
    monkeypatch.setattr(matching, "_MAX_ENTRIES", 1000)  # 11 rows of 90 columns a chunk
    np.testing.assert_array_equal(knn(query, base, 5), whole)
    np.testing.assert_array_equal(whole, brute_force_knn(query, base, 5))


@pytest.mark.parametrize("parts, k", [(4, 5), (2, 5), (3, 1), (5, 12)])
def test_the_k_nearest_of_the_parts_k_nearest_are_the_k_nearest_of_the_whole(parts, k):
    # The symmetry-aided matching searches each CAD part; the parts cover the model, so its
    # unconstrained nn_K is merged from them instead of searched again. Parts may be tiny or
    # smaller than k.
    rng = np.random.default_rng([parts, k])
    query = rng.normal(size=(120, 32)).astype(np.float32)
    base = rng.normal(size=(300, 32)).astype(np.float32)
    labels = rng.integers(0, parts, size=len(base))
    labels[:parts] = np.arange(parts)
    labels[parts : parts + 3] = parts  # one more part of 3 points, fewer than k when k > 3
    indices, distances = [], []
    for i in range(parts + 1):
        members = np.flatnonzero(labels == i)
        idx, dist = knn_with_distances(query, base[members], k)
        indices.append(members[idx])
        distances.append(dist)
    np.testing.assert_array_equal(merge_nearest(indices, distances, k), knn(query, base, k))
