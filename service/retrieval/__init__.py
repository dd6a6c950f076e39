"""Retrieval (paper Sec. IV-B): the CAD models nearest to the query by global descriptor
(search.py, FAISS through the index), re-ranked by the aligned Chamfer distance of the shapes
themselves (rerank.py)."""
