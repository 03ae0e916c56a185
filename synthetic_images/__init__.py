"""Geometrically exact rendering of multi-camera marker sessions with ground truth.

Only tests, benchmarks and the ``markerlab demo`` / ``markerlab synth`` commands import this
package; the measuring code never does.
"""

from synthetic_images.session import make_session

__all__ = ["make_session"]
