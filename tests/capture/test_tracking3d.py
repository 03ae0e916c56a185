"""Linking unlabelled 3D points into tracks: true paths, reconstructed points, crossings, gaps."""

from functools import cache

import numpy as np
import pytest

from capture.correspondence import FramePoints, reconstruct_frames
from capture.tracking3d import TrackingError, Tracks, link_tracks
from tests.capture import spheres_scene as S


def _points_from_paths(paths: np.ndarray, seen: np.ndarray | None = None, group=None) -> FramePoints:
    """FramePoints of (n_frames, M, 3) paths where `seen`; returns points and the marker of each."""
    F, M = paths.shape[:2]
    seen = np.ones((F, M), bool) if seen is None else seen
    f, m = np.nonzero(seen)
    g = None if group is None else np.asarray(group)[m]
    pts = FramePoints.from_arrays(f, paths[f, m], group=g, n_frames=F,
                                  groups=("spheres",) if group is None else ("a", "b"))
    return pts, m                                         # from_arrays keeps this (frame) order


def _purity(tracks: Tracks, marker: np.ndarray) -> tuple[int, int]:
    """(tracks holding more than one marker, markers' runs split into more than one track)."""
    ok = tracks.track >= 0
    pairs = np.unique(np.stack([tracks.track[ok], marker[ok]], axis=1), axis=0)
    mixed = int((np.bincount(pairs[:, 0]) > 1).sum())
    return mixed, len(pairs)


@cache
def _walk(seed=0, spurious=0.0):
    scene = S.sphere_scene(seed=seed, four_sphere_plates=True, remove=("LMMA", "RMMA"))
    rig = S.rig()
    tables, ids = S.observe(rig, scene, seed=seed, spurious=spurious)
    pts = reconstruct_frames(rig, tables)
    return scene, pts, S.point_truth(pts, ids, scene)


def test_true_paths_give_one_track_per_continuous_run():
    """Exact walking paths (50 Hz, the foot up to 71 mm per frame), each marker hidden at random."""
    scene = S.sphere_scene(seed=0, four_sphere_plates=True)
    rng = np.random.default_rng(0)
    seen = rng.random(scene.positions.shape[:2]) > 0.05
    pts, marker = _points_from_paths(scene.positions, seen)
    tracks = link_tracks(pts, min_length=1)
    mixed, _ = _purity(tracks, marker)
    assert mixed == 0 and tracks.n_split == 0
    # one track per run of consecutive frames of each marker, but for a link or two missed where
    # a marker seen again borrows a velocity from a neighbour on another segment (measured 1)
    runs = sum(int(np.sum(np.diff(np.r_[0, s.astype(int), 0]) == 1)) for s in seen.T)
    assert runs <= tracks.n_tracks <= runs + 3
    np.testing.assert_array_equal(tracks.length, tracks.stop - tracks.start)


@pytest.mark.parametrize("seed", [0, 1])
def test_reconstructed_points_tracks_are_pure(seed):
    scene, pts, truth = _walk(seed)
    tracks = link_tracks(pts, min_length=1)
    ok = truth >= 0
    sub = Tracks(pts, np.where(ok, tracks.track, -1), tracks.start, tracks.stop, tracks.length,
                 tracks.group)
    mixed, _ = _purity(sub, truth)
    assert mixed == 0
    assert tracks.length.mean() > 35                # frames (measured 42, 100-frame trial)


def test_short_tracks_are_ghosts():
    """With stray reflections (2 per image) ghosts are 1.1 % of the points but last a frame:
    dropping tracks shorter than 2 leaves 0.2 %, and costs 0.5 % of the markers' samples."""
    scene, pts, truth = _walk(2, spurious=2.0)
    all_tracks = link_tracks(pts, min_length=1)
    kept = link_tracks(pts, min_length=2)
    assert (truth < 0).mean() > 0.008
    inside = kept.track >= 0
    assert (truth[inside] < 0).mean() < 0.005       # measured 0.21 %
    assert ((truth >= 0) & ~inside).sum() / (truth >= 0).sum() < 0.01
    assert kept.n_tracks < all_tracks.n_tracks


def test_crossing_markers_split_instead_of_swapping():
    """Two markers crossing 5 mm apart: the link is ambiguous, both tracks end there."""
    t = np.arange(40)[:, None]
    a = np.concatenate([0.01 * t, np.zeros_like(t), np.full_like(t, 1.0, dtype=float)], axis=1)
    b = np.concatenate([0.395 - 0.01 * t, np.full_like(t, 0.002, dtype=float), np.ones_like(t, dtype=float)], axis=1)
    paths = np.stack([a, b], axis=1)
    pts, marker = _points_from_paths(paths)
    tracks = link_tracks(pts, min_length=1)
    mixed, _ = _purity(tracks, marker)
    assert mixed == 0 and tracks.n_split >= 1 and tracks.n_tracks >= 4


def test_a_marker_seen_again_borrows_its_neighbours_velocity():
    """A marker 50 mm from another on the same rigid segment, moving 60 mm per frame, reappears
    after a gap: its second frame is linked although it has no velocity of its own yet."""
    t = np.arange(30)[:, None].astype(float)
    a = np.concatenate([0.06 * t, np.zeros_like(t), np.ones_like(t)], axis=1)
    b = a + [0.0, 0.05, 0.0]
    seen = np.ones((30, 2), bool)
    seen[10:15, 1] = False
    pts, marker = _points_from_paths(np.stack([a, b], axis=1), seen)
    tracks = link_tracks(pts, min_length=1, gate=0.02)
    assert tracks.n_tracks == 3                     # a; b before and after its gap
    np.testing.assert_array_equal(np.sort(tracks.length), [10, 15, 30])


def test_gaps_bridged_when_asked_and_groups_kept_apart():
    t = np.arange(20)[:, None].astype(float)
    a = np.concatenate([0.01 * t, np.zeros_like(t), np.ones_like(t)], axis=1)
    seen = np.ones((20, 2), bool)
    seen[8:10, 0] = False
    paths = np.stack([a, a + [0.0, 0.0, 0.002]], axis=1)   # two colours 2 mm apart
    pts, marker = _points_from_paths(paths, seen, group=[0, 1])
    tracks = link_tracks(pts, max_gap=2, min_length=1, ambiguity=0.001)
    assert tracks.n_tracks == 2
    np.testing.assert_array_equal(np.sort(tracks.group), [0, 1])
    dense = tracks.positions()
    assert dense.shape == (20, 2, 3) and np.isnan(dense[8:10]).any()


def test_bad_input():
    pts, _ = _points_from_paths(np.zeros((3, 1, 3)))
    with pytest.raises(TrackingError, match="FramePoints"):
        link_tracks(np.zeros((3, 3)))
    with pytest.raises(TrackingError, match="larger than `ambiguity`"):
        link_tracks(pts, gate=0.01, ambiguity=0.02)
    with pytest.raises(TrackingError, match="min_length"):
        link_tracks(pts, min_length=0)
