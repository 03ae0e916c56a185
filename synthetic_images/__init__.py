"""Geometrically exact rendering of multi-camera marker sessions with ground truth."""
