"""Rigid fits behind the labelling, against independent references (kinematics.frames.fit_pose,
brute-force assignment, Monte Carlo)."""

import itertools

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from capture.segment_fit import (
    apply,
    assign_points,
    consistent_poses,
    match_segment,
    prediction_spread,
    refine_assignment,
    rigid_fits,
    segment_residuals,
)
from kinematics.frames import fit_pose


def _pose(rng):
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    T[:3, 3] = rng.uniform(-1, 1, 3)
    return T


def test_rigid_fits_agree_with_fit_pose():
    rng = np.random.default_rng(0)
    ref = rng.normal(size=(6, 3)) * 0.1
    T = np.stack([_pose(rng) for _ in range(200)])
    obs = apply(T, ref) + rng.normal(0, 1e-3, (200, 6, 3))
    obs[rng.random((200, 6)) < 0.3] = np.nan
    ours, theirs = rigid_fits(ref, obs), fit_pose(ref, obs)
    ok = np.isfinite(theirs[:, 0, 0])
    np.testing.assert_array_equal(np.isfinite(ours[:, 0, 0]), ok)
    np.testing.assert_allclose(ours[ok], theirs[ok], atol=1e-9)
    # one reference per batch item
    refs = rng.normal(size=(200, 6, 3)) * 0.1
    per = rigid_fits(refs, apply(T, refs))
    np.testing.assert_allclose(per, T, atol=1e-9)


def test_assignment_is_the_optimal_one():
    rng = np.random.default_rng(1)
    for _ in range(20):
        pred = rng.uniform(0, 0.1, (5, 3))
        pts = pred[rng.permutation(5)] + rng.normal(0, 0.01, (5, 3))
        rows, cols, dist = assign_points(pred, pts, gate=1.0)
        best = min(itertools.permutations(range(5)),
                   key=lambda p: sum(np.linalg.norm(pred[i] - pts[j]) for i, j in enumerate(p)))
        np.testing.assert_array_equal(cols[np.argsort(rows)], best)
    rows, cols, _ = assign_points(pred, pts, gate=0.0)
    assert len(rows) == 0
    groups = np.array([0, 0, 1, 1, 1])
    rows, cols, _ = assign_points(pred, pred, gate=1.0, pred_group=groups, pt_group=1 - groups)
    assert np.all(groups[rows] != groups[cols]) or len(rows) == 0


def test_consistent_poses_leave_out_swapped_markers():
    rng = np.random.default_rng(2)
    ref = rng.normal(size=(6, 3)) * 0.08
    T = np.stack([_pose(rng) for _ in range(50)])
    obs = apply(T, ref) + rng.normal(0, 5e-4, (50, 6, 3))
    obs[10:20, [1, 2]] = obs[10:20, [2, 1]]                 # two labels swapped
    obs[30, 3:] = np.nan                                     # three left: no check possible
    obs[40, [0, 1, 2, 3]] = np.nan                           # two left: no pose
    Tf, bad = consistent_poses(ref[None], obs[:, None], gate=0.01)
    Tf, bad = Tf[:, 0], bad[:, 0]
    expected = np.zeros((50, 6), bool)
    expected[10:20, [1, 2]] = True
    np.testing.assert_array_equal(bad, expected)
    ok = np.isfinite(Tf[:, 0, 0])
    assert not ok[40] and ok.sum() == 49
    np.testing.assert_allclose(Tf[ok][:, :3, 3], T[ok][:, :3, 3], atol=2e-3)


def test_match_segment_finds_a_segment_in_any_pose_and_refuses_its_mirror():
    rng = np.random.default_rng(3)
    ref = np.array([[0.0, 0, 0], [0.08, 0, 0], [0.0, 0.1, 0], [0.03, 0.04, 0.06], [0.05, -0.05, 0.02]])
    for _ in range(10):
        T = _pose(rng)
        seg = apply(T, ref)
        clutter = rng.uniform(-1, 1, (30, 3))
        pts = np.concatenate([clutter, seg + rng.normal(0, 5e-4, seg.shape)])
        fit = match_segment(ref, pts, gate=0.01)
        assert fit is not None and len(fit.rows) == 5
        np.testing.assert_array_equal(fit.cols[np.argsort(fit.rows)], 30 + np.arange(5))
        mirror = seg * [-1.0, 1.0, 1.0]                       # the other side's segment
        fit = match_segment(ref, mirror, gate=0.01)
        assert fit is None or len(fit.rows) < 5


def test_match_segment_ties_need_a_prior():
    rng = np.random.default_rng(4)
    ref = rng.normal(size=(4, 3)) * 0.05
    T1, T2 = _pose(rng), _pose(rng)
    pts = np.concatenate([apply(T1, ref), apply(T2, ref)])     # two identical segments
    assert match_segment(ref, pts, gate=0.01) is None
    fit = match_segment(ref, pts, gate=0.01, prior=apply(T2, ref[:1])[0] + 0.02, pivot=0)
    np.testing.assert_array_equal(np.sort(fit.cols), np.arange(4, 8))


def test_prediction_spread_matches_monte_carlo():
    rng = np.random.default_rng(5)
    line = np.array([[0.0, 0, 0], [0.3, 0.01, 0.0], [0.1, -0.005, 0.004], [0.15, 0.08, 0.0]])
    used = np.array([[True, True, True, False]])
    spread = prediction_spread(line, used, 1e-3)[0]
    sims = []
    for _ in range(400):
        noisy = line[:3] + rng.normal(0, 1e-3, (3, 3))
        Tn = rigid_fits(line[:3], noisy)
        sims.append(np.linalg.norm(apply(Tn, line[3:])[0] - line[3]))
    rms = np.sqrt(np.mean(np.square(sims)))
    assert 0.3 < spread[3] / rms < 3.0                        # an order-of-magnitude bound
    assert spread[3] > 10 * 1e-3                               # nearly collinear: poor
    assert np.isinf(prediction_spread(line, np.array([[True, True, False, False]]), 1e-3)).all()


@pytest.mark.parametrize("scale", [0.5, 2.0])
def test_icp_with_scale_recovers_a_similarity(scale):
    from capture.segment_fit import icp_assign
    rng = np.random.default_rng(6)
    ref = rng.normal(size=(10, 3)) * 0.2
    T = np.eye(4)
    T[:3, :3] = scale * Rotation.from_euler("z", 10, degrees=True).as_matrix()
    T[:3, 3] = [0.02, -0.01, 0.0]
    pts = apply(T, ref)[rng.permutation(10)]
    fit = icp_assign(ref, pts, np.diag([scale, scale, scale, 1.0]), (0.2, 0.1, 0.01), scale=True)
    np.testing.assert_allclose(fit.T, T, atol=1e-9)


def test_a_plate_of_four_spheres_fits_a_three_sphere_plate_twice():
    """A parallelogram holds two copies of the triangle of three of its corners (half a turn
    apart): without a prior the match is refused, with each marker's expected position the
    nearer copy is taken."""
    rng = np.random.default_rng(7)
    p = 0.1
    ref = np.array([[0.0, -p, 0.0], [0.4 * p, 0.0, 0.0], [0.0, p, 0.0]])
    T = _pose(rng)
    plate = apply(T, np.vstack([ref, ref[0] + ref[2] - ref[1]]))
    assert match_segment(ref, plate, gate=0.01) is None
    expected = apply(T, ref) + rng.normal(0, 0.02, (3, 3))    # a template 2 cm off
    fit = match_segment(ref, plate, gate=0.01, prior=expected)
    np.testing.assert_array_equal(fit.cols[np.argsort(fit.rows)], [0, 1, 2])


def test_weighted_rigid_fits_agree_with_duplicated_markers():
    """Weight 2 on a marker is the same fit as that marker given twice."""
    rng = np.random.default_rng(3)
    ref = rng.normal(size=(5, 3)) * 0.1
    obs = apply(_pose(rng), ref) + rng.normal(0, 5e-3, (5, 3))
    w = np.array([2.0, 1.0, 1.0, 1.0, 1.0])
    twice = rigid_fits(np.r_[ref, ref[:1]], np.r_[obs, obs[:1]])
    np.testing.assert_allclose(rigid_fits(ref, obs, w), twice, atol=1e-12)
    assert np.isnan(rigid_fits(ref, obs, [1.0, 1.0, 0.0, 0.0, 0.0])[0, 0])   # 2 markers weighed in


def _two_segments(rng, offset=0.01):
    """Two 4-marker segments 8 cm apart and their points, each marker `offset` off its reference
    site at random; the reference is where the template puts the markers."""
    a = np.array([[0.0, 0.0, 0.0], [0.12, 0.0, 0.0], [0.0, 0.09, 0.0], [0.05, 0.04, 0.07]])
    ref = np.r_[a, a + [0.0, 0.0, -0.08] + [[0.01, 0.0, 0.0]]]
    pts = ref + rng.normal(0, offset, ref.shape)
    return ref, {"upper": np.arange(4), "lower": np.arange(4, 8)}, pts


def test_refine_assignment_undoes_swaps_and_fills_gaps():
    """A marker given its neighbour's point (and one given none) is put right: the assignment
    with every marker at its own point is the cheapest, and each label's margin says how much."""
    rng = np.random.default_rng(4)
    ref, segments, pts = _two_segments(rng)
    right = np.arange(8)
    wrong = right.copy()
    wrong[[1, 5]] = wrong[[5, 1]]               # two markers of different segments swapped
    wrong[3] = -1                               # a marker without its point
    point, margin = refine_assignment(ref, segments, pts, wrong)
    np.testing.assert_array_equal(point, right)
    assert np.all(margin > 0.01)                # metres: every other point fits worse
    again, _ = refine_assignment(ref, segments, pts, right)
    np.testing.assert_array_equal(again, right)
    held, _ = refine_assignment(ref, segments, pts, wrong, fixed=[1, 5])
    np.testing.assert_array_equal(held[[1, 5]], wrong[[1, 5]])   # held markers keep their points
    dist, pred = segment_residuals(ref, segments, pts, right)
    assert np.all(dist < 0.04) and np.isfinite(pred).all()
    d_wrong, _ = segment_residuals(ref, segments, pts, wrong)
    assert np.isnan(d_wrong[3]) and d_wrong[[1, 5]].min() > 0.03


def test_refine_assignment_places_a_segment_anew():
    """A segment assigned one marker out of step (each marker its neighbour's point, a cycle no
    single swap undoes) is placed again as a whole."""
    rng = np.random.default_rng(5)
    ref, segments, pts = _two_segments(rng, offset=0.005)
    cycled = np.arange(8)
    cycled[4:] = [5, 6, 7, 4]
    point, _ = refine_assignment(ref, segments, pts, cycled)
    np.testing.assert_array_equal(point, np.arange(8))
    groups = np.array([0, 0, 0, 0, 1, 1, 1, 1])
    point, _ = refine_assignment(ref, segments, pts, cycled, ref_group=groups, pt_group=groups)
    np.testing.assert_array_equal(point, np.arange(8))
