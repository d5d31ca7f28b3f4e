"""Benchmarks: each section measures reeffield side by side with its peer and writes a table."""
