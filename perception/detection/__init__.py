"""Car detection: the network, its decoding, ONNX runtime, depth refinement, baselines."""
