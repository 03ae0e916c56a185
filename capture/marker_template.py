"""Which marker is on which segment, and where markers sit on a standing subject.

Identical markers are labelled from a description of the subject (what Vicon calls a
labelling skeleton template and Qualisys an AIM model): the segments, the markers each one
carries, and roughly where they are in the standing pose. Two sources:

- **The model** (:class:`kinematics.model.Model`) names the markers of each segment:
  :func:`segment_markers` gives every segment its cluster markers and the markers its
  skeletal frame is built from (through midpoints, e.g. the knee centre from the
  epicondyles), each marker on one segment only: a cluster marker on its cluster's segment,
  a landmark on the first segment (in model order) whose frame uses it directly or through a
  midpoint; markers used only through a regression point (the ASIS and PSIS of the hip
  centres) belong to the regression's segment.
- **The template** (:class:`LabellingTemplate`): each marker's position in a standing body
  frame (x forward, y to the subject's left, z up, origin on the floor below the subject;
  metres) for a subject of a stated height, read from a TOML file; for the model file
  ``<name>.toml`` the default template is ``<name>_template.toml`` beside it (the default
  lower-limb model ships one, ``kinematics/models/lower_limb_template.toml``). The template
  also names the segment of markers the model does not use (e.g. the trochanters).
"""

from __future__ import annotations

import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kinematics.model import DEFAULT_MODEL, Model
from kinematics.validation import MarkerlabError

__all__ = ["LabellingTemplate", "TemplateError", "segment_markers"]


class TemplateError(MarkerlabError):
    """A labelling template file or its use is invalid."""


def _expand(model: Model, name: str, out: list[str]) -> None:
    """Marker labels behind point `name` (midpoints expanded; regressions skipped)."""
    pt = model.points.get(name)
    if pt is None:
        if name not in out:
            out.append(name)
    elif pt.kind == "midpoint":
        for n in pt.of:
            _expand(model, n, out)


def segment_markers(model: Model, extra: Mapping[str, str] | None = None) -> dict[str, tuple[str, ...]]:
    """The markers of each segment of `model`, each marker on one segment.

    Parameters
    ----------
    model : Model
    extra : mapping label -> segment, optional
        Markers the model does not use, and their segment (e.g. ``{"RGTR": "thigh_r"}``).

    Returns
    -------
    dict str -> tuple of str
        Segment -> its markers (cluster first), in model order.
    """
    owner: dict[str, str] = {}
    for seg in model.segments.values():
        for label in seg.cluster:
            owner.setdefault(label, seg.name)
    for pt in model.points.values():               # regression points: their segment's markers
        if pt.kind == "regression" and pt.segment in model.segments:
            for label in pt.of:
                if label not in model.points:
                    owner.setdefault(label, pt.segment)
    for seg in model.segments.values():
        used: list[str] = []
        for name in seg.points:
            _expand(model, name, used)
        for label in used:
            owner.setdefault(label, seg.name)
    for label, seg in (extra or {}).items():
        if seg not in model.segments:
            raise TemplateError(f"Marker {label!r} is given segment {seg!r}, which model {model.name!r} "
                                f"({model.source}) does not have; its segments: {', '.join(model.segments)}.")
        owner.setdefault(label, seg)
    out: dict[str, list[str]] = {name: [] for name in model.segments}
    for label, seg in owner.items():
        out[seg].append(label)
    for seg in model.segments.values():             # cluster markers first, in cluster order
        rest = [lab for lab in out[seg.name] if lab not in seg.cluster]
        out[seg.name] = [lab for lab in seg.cluster] + rest
    return {k: tuple(v) for k, v in out.items()}


@dataclass(frozen=True, eq=False)
class LabellingTemplate:
    """Marker positions on a standing subject, by segment.

    Attributes
    ----------
    name : str
    labels : tuple of str
        Markers, in file order.
    positions : ndarray of shape (n, 3)
        Standing body frame (x forward, y left, z up, origin on the floor), metres.
    segments : mapping label -> segment, optional
        The segment of markers the model does not name.
    height : float
        Height of the subject the positions are for, metres.
    source : str
        Where it was read from, for messages.
    """

    name: str
    labels: tuple[str, ...]
    positions: np.ndarray
    segments: Mapping[str, str]
    height: float
    source: str = "<template>"

    def __post_init__(self):
        self.positions.setflags(write=False)

    @classmethod
    def load(cls, path) -> LabellingTemplate:
        """Read a template TOML file (see kinematics/models/lower_limb_template.toml)."""
        path = Path(path)
        try:
            doc = tomllib.loads(path.read_text(encoding="utf-8"))
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise TemplateError(f"Cannot read labelling template {path}: {exc}.") from None
        head = doc.get("template", {})
        markers = doc.get("markers")
        if not isinstance(markers, dict) or not markers:
            raise TemplateError(f"Labelling template {path} has no [markers] table; expected lines like "
                                "RASI = [x, y, z] (metres, x forward, y left, z up).")
        pos = []
        for label, xyz in markers.items():
            if not (isinstance(xyz, list) and len(xyz) == 3 and all(isinstance(v, int | float) for v in xyz)):
                raise TemplateError(f"Labelling template {path}: markers.{label} should be [x, y, z] in "
                                    f"metres, got {xyz!r}.")
            pos.append([float(v) for v in xyz])
        height = head.get("height", 1.75)
        if not (isinstance(height, int | float) and 1.0 <= height <= 2.3):
            raise TemplateError(f"Labelling template {path}: template.height should be the subject's "
                                f"height in metres (1.0..2.3), got {height!r}.")
        segs = doc.get("segments", {})
        if not isinstance(segs, dict) or not all(isinstance(v, str) for v in segs.values()):
            raise TemplateError(f"Labelling template {path}: [segments] should map marker labels to "
                                "segment names, e.g. RGTR = \"thigh_r\".")
        return cls(str(head.get("name", path.stem)), tuple(markers), np.array(pos), dict(segs),
                   float(height), str(path))

    @classmethod
    def for_model(cls, model: Model) -> LabellingTemplate:
        """The template beside the model's file (``<model>_template.toml``)."""
        src = Path(model.source) if model.source and not model.source.startswith("<") else DEFAULT_MODEL
        path = src.with_name(f"{src.stem}_template.toml")
        if not path.is_file():
            raise TemplateError(
                f"Model {model.name!r} ({model.source}) has no labelling template {path}. Likely fix: "
                "write one (marker positions on a standing subject, see "
                "kinematics/models/lower_limb_template.toml), or label one static frame by hand and "
                "pass it as hand_labels.")
        return cls.load(path)

    def markers_by_segment(self, model: Model) -> dict[str, tuple[str, ...]]:
        """:func:`segment_markers` of the model with this template's extra segments, restricted to
        the markers this template places."""
        seg = segment_markers(model, {k: v for k, v in self.segments.items() if k in self.labels})
        return {name: tuple(lab for lab in labs if lab in self.labels) for name, labs in seg.items()}
