"""Benchmarks that print timings as ratios to a baseline measured in the same run."""
