"""Feature matching's inner loop, compiled (numba): the k smallest of each row of feature
distances (matching.knn_with_distances).

Why compiled: at the sizes of one registration (about 1,000 x 1,000 features) the selection,
not the distances' matrix product, is the cost; one pass per row keeps its k smallest without
sorting or striking out, in the float32 arithmetic of the numpy code it replaced.

The kernel has an explicit signature, so it is compiled when this module is imported (the
service's start-up), never inside a request, and cached (service/jit.py).
"""

import numpy as np

from service.jit import compiled


@compiled("Tuple((i8[:, ::1], f4[:, ::1]))(f4[:, ::1], f4[::1], i8)")
def k_smallest_distances(products, base_sq, k):
    """Of each row i, the k columns j with the smallest |b_j|^2 - 2 q_i.b_j (the squared
    distance less |q_i|^2) and those values, smallest first, ties to the lower column.
    products: (n, m) float32 q_i.b_j (one matrix product); base_sq: (m,) |b_j|^2. float32
    arithmetic, as numpy's `products * -2 + base_sq` on the same arrays. One pass per row,
    keeping the k best in order: a compare per entry, almost never more."""
    n, m = products.shape
    idx = np.empty((n, k), np.int64)
    best = np.empty((n, k), np.float32)
    minus_two = np.float32(-2.0)
    for r in range(n):
        filled = 0
        for j in range(m):
            v = minus_two * products[r, j] + base_sq[j]
            if filled == k and not v < best[r, k - 1]:
                continue
            slot = filled if filled < k else k - 1
            while slot > 0 and v < best[r, slot - 1]:  # shift the larger ones down
                best[r, slot], idx[r, slot] = best[r, slot - 1], idx[r, slot - 1]
                slot -= 1
            best[r, slot], idx[r, slot] = v, j
            filled = min(filled + 1, k)
    return idx, best
