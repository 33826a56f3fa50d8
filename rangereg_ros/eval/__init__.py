"""Evaluation: trajectory files and error metrics, ground-truth files, the kiss-icp cross-check."""
