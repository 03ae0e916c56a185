"""A walking subject wearing identical spheres, seen by the default rig: 2D blobs with known truth.

No images are rendered: every sphere centre is projected through each camera's lens model,
with the occlusion a camera would see and the noise a blob detector leaves:

- the marker set of docs/markers.md as identical spheres, where the renderer puts them
  (synthetic_images.scene.marker_geometry with ``kind="spheres"``: the landmark spheres one
  radius off their sites, the heel and toe on the foot's midline, the cluster spheres one radius
  above the plate where its tags' centres would be); ``four_sphere_plates`` adds a fourth
  sphere per plate, as labs' 4-marker plates have;
- optionally each landmark moved off its site by a random offset along the skin (across the
  direction from the segment's long axis; on the feet, across the site's normal), fixed in its
  segment, and each cluster plate moved by twice as much (its spheres together: the plate is
  rigid) and turned about its normal (another subject, another experimenter);
- occlusion by the body: a sphere is hidden from a camera when the line of sight to its centre
  passes within ``0.5 radius`` of a body capsule's surface (the legs, the pelvis, the feet,
  each other);
- merged blobs: two spheres whose images overlap are split with 0.25 px extra error (as
  capture.blobs measures), three or more are lost;
- Gaussian pixel noise, random dropouts (arms, reflections lost), optional spurious blobs
  (stray reflections) near the subject, the image bounds.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, replace

import numpy as np

from calibration.rig import CameraRig
from capture.blobs import BlobTable
from synthetic_images.layout import volume_centre
from synthetic_images.rig import default_rig
from synthetic_images.scene import marker_geometry
from synthetic_images.session import SessionSpec
from synthetic_images.subject import CLUSTERS, MEDIAL


@dataclass
class SphereScene:
    """True sphere centres over a trial and what occludes them."""

    labels: tuple
    positions: np.ndarray          # (n_frames, M, 3) lab metres
    segment: dict                  # label -> subject segment
    capsules: list                 # (a (n, 3), b (n, 3), radius)
    radius: float
    rate: float
    T_lab_seg: dict                # segment -> (n, 4, 4)

    @property
    def n_frames(self) -> int:
        return self.positions.shape[0]


def _rot(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation matrices (..., 3, 3) about unit axes (..., 3) by `angle` (Rodrigues)."""
    k = axis / np.linalg.norm(axis, axis=-1, keepdims=True)
    K = np.zeros(k.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -k[..., 2], k[..., 1], -k[..., 0]
    K[..., 1, 0], K[..., 2, 0], K[..., 2, 1] = k[..., 2], -k[..., 1], k[..., 0]
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def sphere_scene(*, static: bool = False, frames: int = 100, rate: float = 50.0, height: float = 1.75,
                 diameter: float = 0.025, four_sphere_plates: bool = False, remove=None,
                 placement_sd: float = 0.0, plate_turn_deg: float = 0.0, position=None,
                 static_heading_deg: float = 0.0, seed: int = 0) -> SphereScene:
    """The walking (or standing) subject of a default synthetic session, wearing spheres."""
    spec = SessionSpec(frames=frames, rate=rate, height=height, markers="spheres", sphere_diameter=diameter)
    subject = spec.subject()
    if static:
        subject = replace(subject, heading=np.deg2rad(static_heading_deg))
    times = np.arange(frames) / rate
    c = volume_centre()
    pos = position if position is not None else (c[0] - 0.1, c[1])
    state = subject.state(times, static=static, position=pos)
    if remove is None:
        remove = () if static else MEDIAL
    geo = marker_geometry(subject, state, spec.marker_set, remove=remove)
    r = diameter / 2
    points, segment = {}, {}
    for label, site in subject.sites.items():
        if label in geo.points:
            points[label] = geo.points[label]
            segment[label] = site.segment
    for seg, labs in CLUSTERS.items():
        ps = [geo.points[lab] for lab in labs]
        normal = np.cross(ps[1] - ps[0], ps[2] - ps[0])                 # the plate's normal
        if four_sphere_plates:
            ps.append(ps[0] + ps[2] - ps[1])
            labs = labs + (labs[0][:-1] + "4",)
        centre = np.mean(ps, axis=0)
        rng = np.random.default_rng([seed, 11, zlib.crc32(seg.encode())])
        if plate_turn_deg:
            R = _rot(normal, np.deg2rad(rng.normal(0, plate_turn_deg)))
            ps = [centre + np.einsum("nij,nj->ni", R, p - centre) for p in ps]
        for lab, p in zip(labs, ps):
            points[lab] = p
            segment[lab] = seg
    labels = tuple(points)
    P = np.stack([points[k] for k in labels], axis=1)
    if placement_sd:                # the same offset of a marker in every trial of the subject
        # a landmark moves on its own; a plate's spheres move together, by twice as much (the plate
        # is rigid: one offset, along the skin under the plate's centre)
        plate = {k: seg for seg, labs in CLUSTERS.items() for k in labs + (labs[0][:-1] + "4",)}
        R = np.stack([state.T_lab_seg[segment[k]][:, :3, :3] for k in labels], axis=1)
        t = np.stack([state.T_lab_seg[segment[k]][:, :3, 3] for k in labels], axis=1)
        local = np.einsum("mji,mj->mi", R[0], P[0] - t[0])             # in the segment frame
        where = np.array([local[[j for j, o in enumerate(labels) if plate.get(o) == plate[lab]]].mean(axis=0)
                          if lab in plate else local[k] for k, lab in enumerate(labels)])
        radial = where * [1.0, 0.0, 1.0]                               # off the long (y) axis
        for k, lab in enumerate(labels):        # a foot's skin: across its site's normal
            if segment[lab].startswith("foot"):
                radial[k] = subject.sites[lab].normal
        radial /= np.linalg.norm(radial, axis=1, keepdims=True)
        off = np.array([np.random.default_rng([seed, 12, zlib.crc32(plate.get(k, k).encode())])
                        .normal(0.0, placement_sd * (2 if k in plate else 1), 3) for k in labels])
        off -= np.sum(off * radial, axis=1, keepdims=True) * radial    # along the skin
        P = P + np.einsum("fmij,mj->fmi", R, off)
    caps = [(a, b, rad) for _, a, b, rad, _ in geo.capsules]
    return SphereScene(labels, P, segment, caps, r, rate, state.T_lab_seg)


def _segment_distance(p1, q1, p2, q2):
    """Closest distance between segments p1-q1 and p2-q2 (broadcast arrays (..., 3))."""
    d1, d2, r = q1 - p1, q2 - p2, p1 - p2
    a = np.sum(d1 * d1, -1)
    e = np.sum(d2 * d2, -1)
    f = np.sum(d2 * r, -1)
    c = np.sum(d1 * r, -1)
    b = np.sum(d1 * d2, -1)
    denom = a * e - b * b
    with np.errstate(invalid="ignore", divide="ignore"):
        s = np.where(denom > 1e-12, np.clip((b * f - c * e) / denom, 0, 1), 0.0)
        t = (b * s + f) / e
        s = np.where(t < 0, np.clip(-c / a, 0, 1), np.where(t > 1, np.clip((b - c) / a, 0, 1), s))
    t = np.clip(t, 0, 1)
    return np.linalg.norm(p1 + d1 * s[..., None] - (p2 + d2 * t[..., None]), axis=-1)


def visible(cam, scene: SphereScene) -> np.ndarray:
    """(n_frames, M) bool: the sphere's centre is in the image and not hidden by the body."""
    P = scene.positions
    C = cam.center
    hidden = np.zeros(P.shape[:2], bool)
    for a, b, rad in scene.capsules:
        d = _segment_distance(C, P, a[:, None], b[:, None])
        hidden |= d < rad + 0.5 * scene.radius
    px = cam.project(P)
    w, h = cam.size
    inside = (px[..., 0] > 2) & (px[..., 0] < w - 3) & (px[..., 1] > 2) & (px[..., 1] < h - 3)
    return ~hidden & inside


def observe(rig, scene: SphereScene, *, noise_px: float = 0.3, dropout: float = 0.02, spurious: float = 0.0,
            groups=None, group_names=("spheres",), seed: int = 0):
    """2D blobs of every camera: (list of BlobTable, list of (K,) true marker index per blob, -1 spurious)."""
    rng = np.random.default_rng([seed, 13])
    groups = np.zeros(len(scene.labels), np.int64) if groups is None else np.asarray(groups)
    tables, truth = [], []
    F, M = scene.positions.shape[:2]
    for cam in rig:
        vis = visible(cam, scene) & (rng.random((F, M)) >= dropout)
        px = cam.project(scene.positions)
        z = scene.positions @ cam.rotation_matrix[2] + cam.translation[2]
        rad_px = cam.matrix[0, 0] * scene.radius / z
        d = np.linalg.norm(px[:, :, None] - px[:, None], axis=-1)
        overlap = (d < rad_px[:, :, None] + rad_px[:, None]) & vis[:, :, None] & vis[:, None]
        overlap[:, np.arange(M), np.arange(M)] = False
        n_over = overlap.sum(axis=2)
        vis &= n_over <= 1
        px = px + rng.normal(0, noise_px, px.shape) + (n_over == 1)[..., None] * rng.normal(0, 0.25, px.shape)
        f, m = np.nonzero(vis)
        centres, frame, ids, grp = [px[f, m]], [f], [m], [groups[m]]
        if spurious:
            n = rng.poisson(spurious, F)
            fs = np.repeat(np.arange(F), n)
            lo = np.nanmin(np.where(vis[..., None], px, np.nan), axis=1)[fs]
            hi = np.nanmax(np.where(vis[..., None], px, np.nan), axis=1)[fs]
            ok = np.isfinite(lo).all(axis=1)
            sp = lo + rng.random(lo.shape) * (hi - lo)
            centres.append(sp[ok])
            frame.append(fs[ok])
            ids.append(np.full(ok.sum(), -1))
            grp.append(rng.integers(0, len(group_names), ok.sum()))
        frame = np.concatenate(frame)
        order = np.argsort(frame, kind="stable")
        tables.append(BlobTable(frame[order], np.concatenate(centres)[order],
                                np.concatenate(grp)[order], None, tuple(group_names), F))
        truth.append(np.concatenate(ids)[order])
    return tables, truth


def rig(n_cameras: int = 4, size=(1280, 720), seed: int = 0) -> CameraRig:
    return CameraRig(default_rig(n_cameras, size, seed=seed))


def side_groups(labels) -> np.ndarray:
    """Three colour groups: the subject's left side, right side, and the sacral plate."""
    return np.array([0 if k[0] == "L" else 1 if k[0] == "R" else 2 for k in labels])


def point_truth(points, truth_ids, scene: SphereScene | None = None, tol: float = 0.01) -> np.ndarray:
    """True marker index of each reconstructed point, -1 for a ghost: the marker most of its views
    are blobs of (a strict majority), and, with `scene`, within `tol` metres of that marker."""
    ids = np.full(points.views.shape, -1)
    for c, t in enumerate(truth_ids):
        v = points.views[:, c]
        ids[v >= 0, c] = t[v[v >= 0]]
    n_views = (points.views >= 0).sum(axis=1)
    best = np.full(len(ids), -1)
    for c in range(ids.shape[1]):                 # the majority, if there is one
        votes = (ids == ids[:, c:c + 1]).sum(axis=1)
        win = (ids[:, c] >= 0) & (2 * votes > n_views)
        best[win] = ids[win, c]
    if scene is not None:
        ok = best >= 0
        d = np.full(len(best), np.inf)
        d[ok] = np.linalg.norm(points.points[ok] - scene.positions[points.frame[ok], best[ok]], axis=1)
        best[d > tol] = -1
    return best


def reconstructable(tables, truth_ids, n_frames: int, n_markers: int) -> np.ndarray:
    """(n_frames, M) bool: the marker left a blob in two or more cameras."""
    count = np.zeros((n_frames, n_markers), int)
    for t, ids in zip(tables, truth_ids):
        ok = ids >= 0
        np.add.at(count, (t.frame[ok], ids[ok]), 1)
    return count >= 2
