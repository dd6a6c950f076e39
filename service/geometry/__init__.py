"""Geometry that retrieval and registration share: rigid fits and poses (rigid.py), nearest
points, single-direction Chamfer distances and truncated distance fields (distance.py), and
their compiled inner loops (kernels.py)."""
