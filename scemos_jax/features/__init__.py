"""Frozen feature encoders (ONNX image / text encoders, exporters) for the planner's conditioning."""
