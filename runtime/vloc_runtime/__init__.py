"""vloc runtime: deployable localization pipelines over ONNX files (numpy, OpenCV, onnxruntime; never torch)."""

__version__ = "0.1.0"
