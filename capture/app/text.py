"""Numbers written for people: the console lines, the demo's table and the report."""

from __future__ import annotations

__all__ = ["fmt_number"]


def fmt_number(value, digits: int = 2, *, scale: float = 1.0, unit: str = "", missing: str = "n/a") -> str:
    """`value` times `scale`, with `digits` decimals, followed by `unit`.

    Parameters
    ----------
    value : float, int, None or other
        The number; None (not measured) gives `missing`, and a value that is not a number
        its ``str`` unchanged.
    digits : int
        Decimals.
    scale : float
        Factor applied first (e.g. 100 for a fraction shown in percent).
    unit : str
        Appended as given (e.g. ``" %"``).
    missing : str
        Text for None.

    Examples
    --------
    >>> fmt_number(0.4567, 1, scale=100, unit=" %"), fmt_number(None), fmt_number(3, 0)
    ('45.7 %', 'n/a', '3')
    """
    if value is None:
        return missing
    try:
        return f"{float(value) * scale:.{digits}f}{unit}"
    except (TypeError, ValueError):
        return str(value)
