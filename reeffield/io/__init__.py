"""File formats at the edges of the pipeline (PLY, TUM trajectories, cover CSV, reports)."""
