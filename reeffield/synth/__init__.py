"""Procedural reef dives with ground truth: video, depth, labels, poses, gravity, cover, markers."""

from .dive import Dive, DiveSpec, parse_size, write_dive

__all__ = ["Dive", "DiveSpec", "parse_size", "write_dive"]
