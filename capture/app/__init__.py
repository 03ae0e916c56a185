"""The markerlab application: the session file, the pipeline's steps, the command line, the
report and its plots, and the demo.

It sits on the measuring layers (kinematics <- calibration <- capture) and is the only part
of the package, with tests and benchmarks, that uses the renderer (:mod:`synthetic_images`),
for ``markerlab demo`` and ``markerlab synth``. docs/architecture.md draws the layers.
"""
