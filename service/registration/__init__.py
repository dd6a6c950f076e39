"""Registration of a query against CAD models (the paper's Sec. III-IV), one module per step:
correspondences.py (symmetry-aided feature matching; kNN primitives in matching.py, the parts in
symmetry.py), screening.py (RANSAC on every set, ransac.py), verification.py (the runners-up
and principal-axes poses on the geometry), results.py (the lowest-SCD pick) and icp.py (the
polish); engine.py runs them with params.py's parameters, and kernels/ holds their compiled
loops."""
