"""corsair model: training data (procedural shapes) and, with the `train` extra, training/export."""
