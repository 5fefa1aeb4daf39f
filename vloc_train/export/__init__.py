"""ONNX export of any VlocModule, with the metadata of DESIGN.md and onnxruntime verification."""
