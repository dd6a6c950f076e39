"""The CORSAIR encoder in plain PyTorch (needs the `train` extra): sparse convolution, ResUNet
with the embedding head, checkpoints, ONNX export. See model/README.md."""
