"""Structural landmarking (paper Sec. III-A): candidates, graphs and matching."""
