"""Evaluation: reconstruction and physical-plausibility metrics."""
