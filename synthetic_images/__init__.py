"""Geometrically exact rendering of multi-camera marker sessions with ground truth.

Only tests, benchmarks and the ``markerlab demo`` / ``markerlab synth`` commands import this
package; the measuring code never does. :func:`make_session` loads the renderer on first use,
so that :mod:`synthetic_images.truth` (the reader of a rendered session's truth) does not.
"""

__all__ = ["make_session"]


def __getattr__(name: str):
    if name == "make_session":
        from synthetic_images.session import make_session

        return make_session
    raise AttributeError(f"module 'synthetic_images' has no attribute {name!r}")
