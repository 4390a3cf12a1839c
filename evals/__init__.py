"""Evaluation and benchmark scripts for patchwrap."""
