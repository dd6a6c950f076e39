"""A learned global descriptor on a frozen shipped encoder (issue 28, part 1): pooled encoder
levels and the shape distribution (frozen.py), a small head trained on the database's Chamfer
matrix (head.py, fit.py). Measured by `python -m bench.eval.retrieval_head`."""
