"""The model file: its definitions (points, segments, joints) and their parser.

:func:`parse_model` turns the TOML structure of a model file (schema in
:mod:`kinematics.model`) into :class:`Point`, :class:`Segment` and :class:`Joint`
definitions, checking every key: unknown keys, missing keys, wrong types and values, and
circular definitions are :class:`ModelError` whose message names the file, the key and the
likely fix.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from kinematics.anatomy import AXES, REGRESSIONS
from kinematics.angles import SEQUENCES
from kinematics.schema import Schema
from kinematics.validation import MarkerlabError

__all__ = ["FORMAT_VERSION", "Joint", "ModelError", "Point", "Segment", "parse_model"]

#: Version of the model file format (``[model] version``) and of calibration files.
FORMAT_VERSION = 1
_NAME = re.compile(r"[A-Za-z0-9_]+")


class ModelError(MarkerlabError):
    """A model file (or calibration file) is invalid."""


# --------------------------------------------------------------------------- definitions


@dataclass(frozen=True)
class Point:
    """A virtual landmark.

    Attributes
    ----------
    name : str
    kind : {"midpoint", "regression", "local"}
    of : tuple of str
        ``midpoint``: the points averaged. ``regression``: (LASI, RASI, LPSI,
        RPSI) as named in the file (``asis`` then ``psis``).
    segment : str or None
        ``regression`` and ``local``: the segment the point is fixed in.
    method : str or None
        ``regression``: "harrington" or "bell".
    side : str or None
        ``regression``: "right" or "left".
    local : tuple of float or None
        ``local``: coordinates in the segment's skeletal frame, metres.
    """

    name: str
    kind: str
    of: tuple[str, ...] = ()
    segment: str | None = None
    method: str | None = None
    side: str | None = None
    local: tuple[float, float, float] | None = None


@dataclass(frozen=True)
class Segment:
    """A segment: how its skeletal frame is built, and its technical cluster.

    Attributes
    ----------
    name : str
    method : {"isb", "landmarks"}
    origin : str or None
        Point at the frame origin (``landmarks``: None = m2).
    axis : tuple (axis letter, from point, to point) or None
        ``isb``: the primary axis, exact.
    plane : tuple (axis letter, from point, to point) or None
        ``isb``: the second axis, this vector made orthogonal to the primary.
    landmarks : tuple of str
        ``landmarks``: m1, m2, m3 of :func:`kinematics.frames.skeletal_frame`.
    cluster : tuple of str
        Technical markers (empty = none).
    tag_corners : bool
        Add ``<label>_c0`` .. ``<label>_c3`` of each cluster label when present.
    """

    name: str
    method: str
    origin: str | None = None
    axis: tuple[str, str, str] | None = None
    plane: tuple[str, str, str] | None = None
    landmarks: tuple[str, ...] = ()
    cluster: tuple[str, ...] = ()
    tag_corners: bool = False

    @property
    def points(self) -> tuple[str, ...]:
        """Every point the skeletal frame uses, in order, without repeats."""
        names = list(self.landmarks)
        for spec in (self.axis, self.plane):
            if spec is not None:
                names += spec[1:]
        if self.origin is not None:
            names.append(self.origin)
        return tuple(dict.fromkeys(names))

    def cluster_labels(self, available=None) -> tuple[str, ...]:
        """Cluster marker labels, with tag corners among `available` (all corners if None)."""
        labels = list(self.cluster)
        if self.tag_corners:
            for label in self.cluster:
                for k in range(4):
                    corner = f"{label}_c{k}"
                    if available is None or corner in available:
                        labels.append(corner)
        return tuple(labels)


@dataclass(frozen=True)
class Joint:
    """A joint: its two segments, rotation sequence, angle names and clinical signs.

    Attributes
    ----------
    name, proximal, distal : str
    sequence : str
        Three axis letters, e.g. "ZXY".
    convention : {"body", "space"}
    angles : tuple of 3 str
        Angle names in sequence order.
    signs : tuple of 3 float
        ±1 per angle.
    offsets : tuple of 3 float
        Degrees, added after the signs.
    """

    name: str
    proximal: str
    distal: str
    sequence: str
    convention: str
    angles: tuple[str, str, str]
    signs: tuple[float, float, float] = (1.0, 1.0, 1.0)
    offsets: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def columns(self) -> tuple[str, str, str]:
        """File column names ``<joint>_<angle>``."""
        return tuple(f"{self.name}_{a}" for a in self.angles)


# --------------------------------------------------------------------------- parsing


def _directed_axis(p: Schema, value, where: str) -> tuple[str, str, str]:
    """``{ z = ["LASI", "RASI"] }``: an axis letter and the two points it runs from and to."""
    if not isinstance(value, dict) or len(value) != 1:
        raise p.fail(where, f"expected one axis, e.g. {{ z = [\"LASI\", \"RASI\"] }}, got {value!r}.",
                     "give one of x, y, z with the two points it runs from and to.")
    (letter, pts), = value.items()
    if letter not in AXES:
        raise p.fail(where, f"unknown axis {letter!r}.", "use x, y or z.")
    a, b = p.names(pts, f"{where}.{letter}", n=2)
    return (letter, a, b)


def parse_model(data: dict, source: str) -> tuple[str, dict, dict, dict]:
    """Validate a model file's TOML structure and build its definitions.

    Parameters
    ----------
    data : dict
        The parsed TOML (plain dicts and lists).
    source : str
        Where it came from (a path), for messages.

    Returns
    -------
    name : str
    points : dict str -> Point
    segments : dict str -> Segment
    joints : dict str -> Joint
        In file order.

    Raises
    ------
    ModelError
        The first invalid key, named with the file and the likely fix.
    """
    p = Schema(source, ModelError)
    p.table(data, "top level", ["model", "segments", "joints"], ["points"])
    name = _head(p, data["model"])
    points = _points(p, data.get("points", {}))
    segments = _segments(p, data["segments"], points)
    for pt in points.values():
        if pt.segment is not None and pt.segment not in segments:
            raise p.fail(f"points.{pt.name}.segment", f"unknown segment {pt.segment!r}.",
                         f"use one of {', '.join(segments)}.")
    joint_defs = _joints(p, data["joints"], segments)
    _check_references(p, points, segments)
    return name, points, segments, joint_defs


def _head(p: Schema, value) -> str:
    """``[model]``: the model's name (description and version checked)."""
    head = p.table(value, "model", ["name"], ["description", "version"])
    name = p.string(head["name"], "model.name")
    if "description" in head and not isinstance(head["description"], str):
        raise p.fail("model.description", "expected a string.")
    if head.get("version", FORMAT_VERSION) != FORMAT_VERSION:
        raise p.fail("model.version", f"this markerlab reads model format {FORMAT_VERSION}, "
                     f"the file says {head['version']!r}.", f"set version = {FORMAT_VERSION}.")
    return name


def _points(p: Schema, points_raw) -> dict[str, Point]:
    """``[points.<name>]``: virtual landmarks."""
    if not isinstance(points_raw, dict):
        raise p.fail("points", f"expected [points.<name>] tables, got {points_raw!r}.")
    return {pname: _point(p, pname, spec) for pname, spec in points_raw.items()}


def _point(p: Schema, pname: str, spec) -> Point:
    where = f"points.{pname}"
    if not isinstance(spec, dict):
        raise p.fail(where, f"expected a table, got {spec!r}.")
    kinds = [k for k in ("midpoint", "regression", "local") if k in spec]
    if len(kinds) != 1:
        raise p.fail(where, "a point needs exactly one of 'midpoint', 'regression', 'local'.",
                     'e.g. midpoint = ["RLFE", "RMFE"].')
    kind = kinds[0]
    if kind == "midpoint":
        p.table(spec, where, ["midpoint"])
        return Point(pname, "midpoint", of=p.names(spec["midpoint"], f"{where}.midpoint", at_least=2))
    if kind == "regression":
        p.table(spec, where, ["regression", "segment", "side", "asis", "psis"])
        method = p.string(spec["regression"], f"{where}.regression", list(REGRESSIONS))
        asis = p.names(spec["asis"], f"{where}.asis", n=2)
        psis = p.names(spec["psis"], f"{where}.psis", n=2)
        return Point(pname, "regression", of=asis + psis,
                     segment=p.string(spec["segment"], f"{where}.segment"),
                     method=method,
                     side=p.string(spec["side"], f"{where}.side", ["right", "left"]))
    p.table(spec, where, ["local", "segment"])
    return Point(pname, "local", segment=p.string(spec["segment"], f"{where}.segment"),
                 local=p.numbers(spec["local"], f"{where}.local", 3))


def _segments(p: Schema, segs_raw, points: dict) -> dict[str, Segment]:
    """``[segments.<name>]``: skeletal frames and clusters."""
    if not isinstance(segs_raw, dict) or not segs_raw:
        raise p.fail("segments", "expected at least one [segments.<name>] table.")
    segments: dict[str, Segment] = {}
    for sname, spec in segs_raw.items():
        where = f"segments.{sname}"
        if sname in points:
            raise p.fail(where, f"{sname!r} names both a point and a segment.", "rename one of them.")
        segments[sname] = _segment(p, sname, spec)
    return segments


def _segment(p: Schema, sname: str, spec) -> Segment:
    where = f"segments.{sname}"
    if not isinstance(spec, dict):
        raise p.fail(where, f"expected a table, got {spec!r}.")
    if "method" not in spec:
        raise p.fail(where, "missing key 'method'.", 'add method = "isb" or method = "landmarks".')
    method = p.string(spec["method"], f"{where}.method", ["isb", "landmarks"])
    optional = ["cluster", "tag_corners"]
    if method == "isb":
        p.table(spec, where, ["method", "origin", "axis", "plane"], optional)
        axis = _directed_axis(p, spec["axis"], f"{where}.axis")
        plane = _directed_axis(p, spec["plane"], f"{where}.plane")
        if axis[0] == plane[0]:
            raise p.fail(f"{where}.plane", f"the plane axis {plane[0]!r} is the primary axis too.",
                         "name two different axes, e.g. axis = { z = [...] } and plane = { x = [...] }.")
        seg = dict(method=method, origin=p.string(spec["origin"], f"{where}.origin"),
                   axis=axis, plane=plane)
    else:
        p.table(spec, where, ["method", "landmarks"], ["origin", *optional])
        seg = dict(method=method, landmarks=p.names(spec["landmarks"], f"{where}.landmarks", n=3),
                   origin=p.string(spec["origin"], f"{where}.origin") if "origin" in spec else None)
    if "cluster" in spec:
        seg["cluster"] = p.names(spec["cluster"], f"{where}.cluster", at_least=3)
    if "tag_corners" in spec:
        p.boolean(spec["tag_corners"], f"{where}.tag_corners")
        if "cluster" not in spec:
            raise p.fail(f"{where}.tag_corners", "tag_corners needs a cluster.", "add cluster = [...].")
        seg["tag_corners"] = spec["tag_corners"]
    return Segment(sname, **seg)


def _joints(p: Schema, joints_raw, segments: dict) -> dict[str, Joint]:
    """``[joints.<name>]``: segment pairs, rotation sequences, angle names and signs."""
    if not isinstance(joints_raw, dict):
        raise p.fail("joints", "expected [joints.<name>] tables.")
    return {jname: _joint(p, jname, spec, segments) for jname, spec in joints_raw.items()}


def _joint(p: Schema, jname: str, spec, segments: dict) -> Joint:
    where = f"joints.{jname}"
    p.table(spec, where, ["proximal", "distal", "sequence", "convention", "angles"],
            ["signs", "offsets"])
    prox = p.string(spec["proximal"], f"{where}.proximal", list(segments))
    dist = p.string(spec["distal"], f"{where}.distal", list(segments))
    if prox == dist:
        raise p.fail(where, f"proximal and distal are both {prox!r}.", "name two segments.")
    seq = p.string(spec["sequence"], f"{where}.sequence")
    if seq not in SEQUENCES:
        raise p.fail(f"{where}.sequence", f"{seq!r} is not a rotation sequence.",
                     'use three upper-case axis letters with no two neighbours equal, e.g. "ZXY".')
    conv = p.string(spec["convention"], f"{where}.convention", ["body", "space"])
    angles = p.names(spec["angles"], f"{where}.angles", n=3)
    for col in (jname, *angles):
        if not _NAME.fullmatch(col):
            raise p.fail(where, f"{col!r} cannot be part of a file column name "
                         f"('{jname}_<angle>').", "use letters, digits and underscores only.")
    signs = p.numbers(spec.get("signs", [1, 1, 1]), f"{where}.signs", 3)
    if any(s not in (1.0, -1.0) for s in signs):
        raise p.fail(f"{where}.signs", f"signs must be 1 or -1, got {list(signs)}.")
    offsets = p.numbers(spec.get("offsets", [0, 0, 0]), f"{where}.offsets", 3)
    return Joint(jname, prox, dist, seq, conv, angles, signs, offsets)


def _check_references(p: Schema, points: dict, segments: dict) -> None:
    """Reject cycles: a point or segment that (indirectly) needs itself."""
    state: dict[str, int] = {}

    def deps(node: str) -> list[str]:
        if node.startswith("seg:"):
            return [f"pt:{n}" for n in segments[node[4:]].points]
        pt = points.get(node[3:])
        if pt is None:
            return []
        out = [f"pt:{n}" for n in pt.of]
        if pt.segment is not None:   # local points, and regression points once calibrated
            out.append(f"seg:{pt.segment}")
        return out

    def visit(node: str, path: list[str]) -> None:
        if state.get(node) == 2:
            return
        if state.get(node) == 1:
            chain = " -> ".join(n.split(":", 1)[1] for n in path + [node])
            raise p.fail("points", f"circular definition: {chain}.",
                         "a segment's frame cannot use a point fixed in that same segment.")
        state[node] = 1
        for d in deps(node):
            visit(d, path + [node])
        state[node] = 2

    for s in segments:
        visit(f"seg:{s}", [])
