"""Frame sources, marker detection, triangulation, marker trajectories and the session pipeline."""
