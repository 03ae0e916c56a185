"""Input validation shared by every markerlab package.

One helper checks array shapes at the public boundary, so that every function
reports a wrong input the same way: what was expected, what came, and the
likely fix. All user-facing errors derive from :class:`MarkerlabError`, a
``ValueError``; the command line turns them into one message and a non-zero
exit code, never a traceback.
"""

from __future__ import annotations

import re

import numpy as np

__all__ = ["MarkerlabError", "ShapeError", "check_shape"]


class MarkerlabError(ValueError):
    """An error in what the user supplied (data, files, options)."""


class ShapeError(MarkerlabError):
    """An array does not have the shape a function expects."""


_DIM = re.compile(r"\s*(\.\.\.|[A-Za-z_][A-Za-z_0-9]*|\d+)\s*")


def _parse(spec: str) -> list[str]:
    inner = spec.strip()
    if not (inner.startswith("(") and inner.endswith(")")):
        raise ValueError(f"shape spec must look like '(..., 3)', got {spec!r}")
    inner = inner[1:-1].strip().rstrip(",")
    if not inner:
        return []
    dims = []
    for part in inner.split(","):
        m = _DIM.fullmatch(part)
        if m is None:
            raise ValueError(f"bad dimension {part!r} in shape spec {spec!r}")
        dims.append(m.group(1))
    if dims.count("...") > 1 or ("..." in dims and dims[0] != "..."):
        raise ValueError(f"'...' may appear once, first, in shape spec {spec!r}")
    return dims


def check_shape(array, spec: str, name: str, *, dtype=np.float64, hint: str = "") -> np.ndarray:
    """Return `array` as an ndarray of `dtype`, checking its shape against `spec`.

    Parameters
    ----------
    array : array_like
        The value to check.
    spec : str
        Expected shape such as ``"(..., 3)"``, ``"(N, 4, 4)"`` or ``"(3,)"``.
        ``...`` matches any number of leading axes (including none), a name
        matches any length and must be the same wherever the name repeats,
        a number must match exactly.
    name : str
        Name of the argument, used in the message.
    dtype : numpy dtype or None
        Convert to this dtype (float64 by default); None keeps the dtype.
    hint : str
        Likely cause and fix, appended to the message.

    Returns
    -------
    ndarray

    Raises
    ------
    ShapeError
        ``Expected `p_lab` to have shape (..., 3), got (4, 2).``
    """
    try:
        arr = np.asarray(array, dtype=dtype) if dtype is not None else np.asarray(array)
    except (TypeError, ValueError) as exc:
        raise ShapeError(f"Expected `{name}` to be a numeric array of shape {spec}; "
                         f"it could not be converted ({exc}).") from None
    dims = _parse(spec)
    ellipsis = bool(dims) and dims[0] == "..."
    fixed = dims[1:] if ellipsis else dims
    ok = arr.ndim >= len(fixed) if ellipsis else arr.ndim == len(fixed)
    bound: dict[str, int] = {}
    if ok:
        tail = arr.shape[arr.ndim - len(fixed):] if fixed else ()
        for want, got in zip(fixed, tail):
            if want.isdigit():
                if int(want) != got:
                    ok = False
                    break
            elif bound.setdefault(want, got) != got:
                ok = False
                break
    if not ok:
        msg = f"Expected `{name}` to have shape {spec}, got {tuple(arr.shape)}."
        if hint:
            msg += " " + hint
        raise ShapeError(msg)
    return arr
