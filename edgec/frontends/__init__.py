"""Frontends: turn a policy written for another framework into an ONNX model edgec compiles."""
