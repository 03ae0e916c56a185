"""The project's TOML files read and their keys checked, with one set of messages.

Every TOML file of markerlab (session.toml, model files, model calibrations, camera
calibrations) is read by :func:`read_toml` and its keys checked by a :class:`Schema`, so a
mistake reads the same whichever file it is in: the file, the key, what was expected, what
came, and the likely fix, e.g.::

    session.toml: session.frame_rate: expected a number, got 'fast'. Likely fix: write
    session.frame_rate = 1.0 (no quotes).

:func:`read_toml` accepts the UTF-8 byte-order mark that Windows Notepad writes (TOML itself
does not allow it) and turns a file that is not UTF-8 text (another encoding, UTF-16, or a
binary file such as an image given by mistake) into one clear error instead of a decoding
traceback. Line ends are read as Python's text files read them (``\\r\\n`` and ``\\r`` become
``\\n``).
"""

from __future__ import annotations

import codecs
import os
import tomllib
from collections.abc import Sequence
from pathlib import Path

from kinematics.validation import MarkerlabError

__all__ = ["Schema", "read_toml"]

_UTF16_BOMS = (codecs.BOM_UTF16_LE, codecs.BOM_UTF16_BE)


def read_toml(path: str | os.PathLike, *, what: str = "TOML file",
              error: type[MarkerlabError] = MarkerlabError, fix: str = "") -> dict:
    """Read a TOML file, with errors that say what was expected, what came and the fix.

    Parameters
    ----------
    path : str or Path
        The file.
    what : str
        What the file is, for messages ("session file", "model file", ...).
    error : subclass of MarkerlabError
        The exception raised (e.g. the caller's own file error).
    fix : str
        Likely fix when the file cannot be opened (absent, a folder, no permission);
        default: check the path.

    Returns
    -------
    dict
        The parsed document.

    Raises
    ------
    error
        The file cannot be read; it is binary, UTF-16 or not UTF-8; or it is not valid TOML
        (the message gives TOML's line and column).
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise error(f"Cannot read {what} {path}: {exc.strerror or exc}. Likely fix: "
                    f"{fix or 'check the path, and that the file can be read.'}") from None
    try:
        doc = tomllib.loads(_text(data, path, what, error))
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{path} is not valid TOML: {exc}. Likely fix: correct that line.") from None
    return doc


def _text(data: bytes, path: Path, what: str, error: type[MarkerlabError]) -> str:
    """`data` decoded as UTF-8 (a leading byte-order mark dropped), with universal newlines."""
    expected = f"{path}: expected the {what} as UTF-8 text (TOML), got"
    if data.startswith(_UTF16_BOMS):
        raise error(f"{expected} UTF-16 text (it starts with a UTF-16 byte-order mark). Likely "
                    "fix: save it with the encoding UTF-8 (in Windows Notepad: Save As, "
                    "Encoding: UTF-8).")
    zero = data.find(b"\0")
    if zero >= 0:
        raise error(f"{expected} binary data (a zero byte at byte {zero}). Likely fix: check "
                    f"the path; it names a file that is not a {what} (an image, a video, ...).")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        column = exc.start - (data.rfind(b"\n", 0, exc.start) + 1) + 1
        raise error(f"{expected} the byte 0x{data[exc.start]:02X} at line {line}, column {column}, "
                    "which is not UTF-8 (the file is in another encoding, such as Windows-1252 "
                    "or Latin-1). Likely fix: save it with the encoding UTF-8.") from None
    return text.removeprefix("\ufeff").replace("\r\n", "\n").replace("\r", "\n")


class Schema:
    """Checks of the values of one TOML file; each raises `error` naming the file and the key.

    Parameters
    ----------
    source : str or Path
        The file, for messages.
    error : subclass of MarkerlabError
        The exception raised.
    key_paths : bool
        How an unknown or missing key of a table is named: True by its dotted path
        (``session.framerate: unknown key.``, ``session.name: missing.``), False by its
        table with the key quoted (``model: unknown key 'author'.``, ``model: missing key
        'name'.``).
    docs : str, optional
        Where the file's keys are documented, cited when a key is missing.

    Notes
    -----
    Every check returns the value (converted where it says so) or raises; ``where`` is the
    dotted key, ``"top level"`` for the document itself.
    """

    def __init__(self, source, error: type[MarkerlabError] = MarkerlabError, *,
                 key_paths: bool = False, docs: str | None = None):
        self.source = source
        self.error = error
        self.key_paths = key_paths
        self.docs = docs

    def fail(self, where: str, message: str, fix: str = "") -> MarkerlabError:
        """The error ``<file>: <where>: <message> Likely fix: <fix>`` (to raise)."""
        text = f"{self.source}: {where}: {message}"
        if fix:
            text += f" Likely fix: {fix}"
        return self.error(text)

    def _key(self, table: str, key: str, kind: str) -> tuple[str, str]:
        """(where, message) of a `kind` ("unknown" or "missing") `key` of `table`."""
        if not self.key_paths:
            return table, f"{kind} key {key!r}."
        return (key if table == "top level" else f"{table}.{key}"), ("unknown key." if kind == "unknown"
                                                                   else "missing.")

    def table(self, value, where: str, required: Sequence[str], optional: Sequence[str] = ()) -> dict:
        """A table holding every `required` key and no key but those and the `optional` ones."""
        if not isinstance(value, dict):
            raise self.fail(where, f"expected a table, got {type(value).__name__} {value!r}.",
                            f"write it as [{where}] followed by key = value lines.")
        allowed = list(required) + list(optional)
        for key in value:
            if key not in allowed:
                raise self.fail(*self._key(where, key, "unknown"),
                                f"check the spelling; allowed keys are {', '.join(allowed)}.")
        for key in required:
            if key not in value:
                docs = f" (see {self.docs})" if self.docs else ""
                raise self.fail(*self._key(where, key, "missing"),
                                f"add {key} = ... to [{where}]{docs}.")
        return value

    def string(self, value, where: str, choices: Sequence[str] | None = None) -> str:
        """A non-empty string, one of `choices` if given."""
        if not isinstance(value, str) or not value:
            raise self.fail(where, f"expected a non-empty string, got {value!r}.", f'write {where} = "...".')
        if choices is not None and value not in choices:
            raise self.fail(where, f"{value!r} is not one of {', '.join(map(repr, choices))}.",
                            "use one of the listed values.")
        return value

    def names(self, value, where: str, *, n: int | None = None, at_least: int | None = None) -> tuple:
        """A list of distinct non-empty strings: exactly `n`, or at least `at_least`, if given."""
        if not isinstance(value, list) or not all(isinstance(v, str) and v for v in value):
            raise self.fail(where, f"expected a list of names, got {value!r}.", f'write {where} = ["a", "b"].')
        if n is not None and len(value) != n:
            raise self.fail(where, f"expected exactly {n} names, got {len(value)}: {value!r}.")
        if at_least is not None and len(value) < at_least:
            raise self.fail(where, f"expected at least {at_least} names, got {len(value)}: {value!r}.")
        dup = sorted({v for v in value if value.count(v) > 1})
        if dup:
            raise self.fail(where, f"{', '.join(dup)} listed more than once.", "list each name once.")
        return tuple(value)

    def number(self, value, where: str, *, positive: bool = False, minimum: float | None = None) -> float:
        """A number (not a boolean), as float; > 0 if `positive`, >= `minimum` if given."""
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise self.fail(where, f"expected a number, got {value!r}.", f"write {where} = 1.0 (no quotes).")
        v = float(value)
        if positive and not v > 0:
            raise self.fail(where, f"expected a positive number, got {value!r}.", "give a value > 0.")
        if minimum is not None and v < minimum:
            raise self.fail(where, f"expected at least {minimum:g}, got {value!r}.",
                            f"give a value >= {minimum:g}.")
        return v

    def numbers(self, value, where: str, n: int) -> tuple[float, ...]:
        """A list of exactly `n` numbers, as floats."""
        if (not isinstance(value, list) or len(value) != n
                or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in value)):
            raise self.fail(where, f"expected a list of {n} numbers, got {value!r}.")
        return tuple(float(v) for v in value)

    def integer(self, value, where: str, minimum: int | None = None) -> int:
        """A whole number (not a boolean), >= `minimum` if given."""
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.fail(where, f"expected a whole number, got {value!r}.", f"write {where} = 1 (no quotes).")
        if minimum is not None and value < minimum:
            raise self.fail(where, f"expected at least {minimum}, got {value!r}.", f"give a value >= {minimum}.")
        return int(value)

    def boolean(self, value, where: str) -> bool:
        """true or false."""
        if not isinstance(value, bool):
            raise self.fail(where, f"expected true or false, got {value!r}.", f"write {where} = true or false.")
        return value

    def pair(self, value, where: str) -> tuple[int, int]:
        """Two whole numbers ``[nx, ny]``."""
        if (not isinstance(value, list) or len(value) != 2
                or not all(isinstance(v, int) and not isinstance(v, bool) for v in value)):
            raise self.fail(where, f"expected two whole numbers [nx, ny], got {value!r}.",
                            f"write {where} = [8, 6].")
        return int(value[0]), int(value[1])
