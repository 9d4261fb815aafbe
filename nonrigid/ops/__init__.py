"""Geometry operations: pure torch functions with documented shapes."""
