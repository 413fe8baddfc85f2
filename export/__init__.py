"""Export of the trained Q-network to a self-describing ONNX model."""
