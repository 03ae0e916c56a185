"""TOML files read with clear errors (encodings, binary files) and their keys checked."""

import codecs
import tomllib

import pytest

from kinematics.schema import Schema, read_toml
from kinematics.validation import MarkerlabError

TEXT = 'title = "gait lab"\n[session]\nframe_rate = 100.0\nnames = ["cam_0", "café"]\n'


class _FileError(MarkerlabError):
    pass


def _file(tmp_path, data: bytes, name="f.toml"):
    path = tmp_path / name
    path.write_bytes(data)
    return path


@pytest.mark.parametrize("data", [
    TEXT.encode("utf-8"),
    b"\xef\xbb\xbf" + TEXT.encode("utf-8"),                  # the byte-order mark Notepad writes
    TEXT.replace("\n", "\r\n").encode("utf-8"),              # Windows line ends
    b"\xef\xbb\xbf" + TEXT.replace("\n", "\r\n").encode("utf-8"),
], ids=["utf8", "bom", "crlf", "bom-crlf"])
def test_utf8_with_or_without_byte_order_mark_reads_as_tomllib(tmp_path, data):
    assert read_toml(_file(tmp_path, data)) == tomllib.loads(TEXT)


def test_tomllib_alone_rejects_the_byte_order_mark(tmp_path):
    """The reason for read_toml: the standard library's reader refuses Notepad's files."""
    with pytest.raises(tomllib.TOMLDecodeError, match=r"line 1, column 1"):
        tomllib.loads((b"\xef\xbb\xbf" + TEXT.encode("utf-8")).decode("utf-8"))


@pytest.mark.parametrize("data, words", [
    (b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR", r"got binary data \(a zero byte at byte 8\)"),
    (TEXT.encode("utf-16"), r"got UTF-16 text.*Encoding: UTF-8"),
    (codecs.BOM_UTF16_BE + TEXT.encode("utf-16-be"), r"got UTF-16 text"),
    (TEXT.encode("cp1252"), r"got the byte 0xE9 at line 4, column 23, which is not UTF-8"),
])
def test_files_that_are_not_utf8_text_get_one_clear_error(tmp_path, data, words):
    path = _file(tmp_path, data, "session.toml")
    with pytest.raises(_FileError, match=words) as info:
        read_toml(path, what="session file", error=_FileError)
    text = str(info.value)
    assert text.startswith(f"{path}: expected the session file as UTF-8 text (TOML), got ")
    assert "Likely fix: " in text


def test_invalid_toml_and_unreadable_files(tmp_path):
    bad = _file(tmp_path, b'a = 1\nb = "open\n')
    with pytest.raises(_FileError, match=rf"{bad} is not valid TOML: .*line 2.*Likely fix: correct that line"):
        read_toml(bad, error=_FileError)
    with pytest.raises(MarkerlabError, match=r"Cannot read model file .*none\.toml: No such file or "
                                             r"directory\. Likely fix: check the path"):
        read_toml(tmp_path / "none.toml", what="model file")
    with pytest.raises(MarkerlabError, match=r"Cannot read model file .*: Is a directory\. Likely fix: "
                                             r"omit it"):
        read_toml(tmp_path, what="model file", fix="omit it.")


@pytest.mark.parametrize("key_paths, call, message", [
    (True, lambda c: c.table({"a": 1, "x": 2}, "t", ["a"]),
     "f.toml: t.x: unknown key. Likely fix: check the spelling; allowed keys are a."),
    (False, lambda c: c.table({"a": 1, "x": 2}, "t", ["a"]),
     "f.toml: t: unknown key 'x'. Likely fix: check the spelling; allowed keys are a."),
    (True, lambda c: c.table({}, "top level", ["a"]),
     "f.toml: a: missing. Likely fix: add a = ... to [top level] (see docs/f.md)."),
    (False, lambda c: c.table({}, "t", ["a"], ["b"]),
     "f.toml: t: missing key 'a'. Likely fix: add a = ... to [t] (see docs/f.md)."),
    (True, lambda c: c.table([1], "t", ["a"]),
     "f.toml: t: expected a table, got list [1]. Likely fix: write it as [t] followed by key = value lines."),
    (True, lambda c: c.string("", "t.s"), 'f.toml: t.s: expected a non-empty string, got \'\'. Likely fix: '
                                          'write t.s = "...".'),
    (True, lambda c: c.string("c", "t.s", ["a", "b"]),
     "f.toml: t.s: 'c' is not one of 'a', 'b'. Likely fix: use one of the listed values."),
    (True, lambda c: c.names(["a", "b", "a"], "t.n"),
     "f.toml: t.n: a listed more than once. Likely fix: list each name once."),
    (True, lambda c: c.names("a", "t.n"),
     "f.toml: t.n: expected a list of names, got 'a'. Likely fix: write t.n = [\"a\", \"b\"]."),
    (True, lambda c: c.names(["a"], "t.n", n=3), "f.toml: t.n: expected exactly 3 names, got 1: ['a']."),
    (True, lambda c: c.names(["a"], "t.n", at_least=2), "f.toml: t.n: expected at least 2 names, got 1: ['a']."),
    (True, lambda c: c.number(True, "t.x"), "f.toml: t.x: expected a number, got True. Likely fix: write "
                                            "t.x = 1.0 (no quotes)."),
    (True, lambda c: c.number(0, "t.x", positive=True),
     "f.toml: t.x: expected a positive number, got 0. Likely fix: give a value > 0."),
    (True, lambda c: c.number(-1, "t.x", minimum=0.0),
     "f.toml: t.x: expected at least 0, got -1. Likely fix: give a value >= 0."),
    (True, lambda c: c.numbers([1, "2", 3], "t.x", 3), "f.toml: t.x: expected a list of 3 numbers, got [1, '2', 3]."),
    (True, lambda c: c.integer(1.5, "t.i"), "f.toml: t.i: expected a whole number, got 1.5. Likely fix: write "
                                            "t.i = 1 (no quotes)."),
    (True, lambda c: c.integer(-2, "t.i", minimum=0),
     "f.toml: t.i: expected at least 0, got -2. Likely fix: give a value >= 0."),
    (True, lambda c: c.boolean(1, "t.b"), "f.toml: t.b: expected true or false, got 1. Likely fix: write "
                                          "t.b = true or false."),
    (True, lambda c: c.pair([8, True], "t.p"), "f.toml: t.p: expected two whole numbers [nx, ny], got "
                                               "[8, True]. Likely fix: write t.p = [8, 6]."),
])
def test_schema_messages_name_the_file_the_key_and_the_fix(key_paths, call, message):
    c = Schema("f.toml", _FileError, key_paths=key_paths, docs="docs/f.md")
    with pytest.raises(_FileError) as info:
        call(c)
    assert str(info.value) == message


def test_schema_returns_checked_values():
    c = Schema("f.toml")
    doc = {"a": 1, "b": [1, 2.5, 3]}
    assert c.table(doc, "top level", ["a"], ["b"]) is doc
    assert c.number(3, "a") == 3.0 and isinstance(c.number(3, "a"), float)
    assert c.numbers(doc["b"], "b", 3) == (1.0, 2.5, 3.0)
    assert c.integer(4, "i", minimum=4) == 4
    assert c.names(["x", "y"], "n", n=2) == ("x", "y")
    assert c.pair([8, 6], "p") == (8, 6)
    assert c.boolean(False, "f") is False
    assert c.string("body", "s", ["body", "space"]) == "body"
