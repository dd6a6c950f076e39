"""corsair index: the on-disk CAD catalog and its FAISS retrieval index (numpy in, numpy out)."""
