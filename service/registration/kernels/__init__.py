"""The registration stages' compiled kernels (numba), one module per stage: RANSAC's (ransac.py),
feature matching's (matching.py) and the ICP polish's (icp.py). The rigid fits and the
distance-field lookup they share with the rest of the geometry are service/geometry/kernels.py.
Each module compiles its kernels when it is imported (service/jit.py)."""
