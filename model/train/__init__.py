"""Training of the CORSAIR encoder (paper Sec. IV-A/B; needs the `train` extra).

config (TrainConfig, every knob) -> data (shapes, augmentation, (Y, P, N) triplets) ->
chamfer (the matrix D, cached) -> pairs (P_G / N_G, local point pairs in NCC) -> batch (voxels,
maps, tensors) -> losses (contrastive, hardest negatives, triplet) -> loop (optimiser,
checkpoints, resume) with validate (held-out real shapes). See model/README.md, "Training".
"""
