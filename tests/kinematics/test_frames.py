"""Tests for kinematics.frames: the seed's three-marker frames and the least-squares cluster fit."""

import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from kinematics import frames
from kinematics.validation import MarkerlabError, ShapeError

# A 4-marker plate, segment frame, metres (not planar, radius about 6 cm).
CLUSTER = np.array([[0.06, 0.00, 0.00],
                    [0.00, 0.05, 0.01],
                    [-0.05, -0.01, 0.00],
                    [0.01, -0.04, 0.03]])


def rigid(rng, n):
    R = Rotation.random(n, rng=rng).as_matrix()
    t = rng.uniform(-2, 2, size=(n, 3))
    return R, t


def place(R, t, ref):
    return np.einsum("nij,mj->nmi", R, ref) + t[:, None, :]


def assert_rigid_frames(T):
    R = T[..., :3, :3]
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape),
                               atol=1e-12)  # orthonormal to rounding
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    np.testing.assert_array_equal(T[..., 3, :], np.broadcast_to([0, 0, 0, 1], T.shape[:-1]))


# --- skeletal_frame / segment_frame -------------------------------------------------------

def test_skeletal_frame_hand_value():
    # m2 = (1, 2, 3); m3 0.4 m below it; m1 0.1 m along +X.
    # fx = (0, 0, -0.4) x (0.1, 0, 0) = (0, -0.04, 0) -> (0, -1, 0)
    # fz = m2 - m3 = (0, 0, 0.4) -> (0, 0, 1);  fy = fz x fx = (1, 0, 0)
    m2 = np.array([1.0, 2.0, 3.0])
    T = frames.skeletal_frame(m2 + [0.1, 0, 0], m2, m2 + [0, 0, -0.4])
    expected = np.array([[0.0, 1.0, 0.0, 1.0],
                         [-1.0, 0.0, 0.0, 2.0],
                         [0.0, 0.0, 1.0, 3.0],
                         [0.0, 0.0, 0.0, 1.0]])
    np.testing.assert_allclose(T, expected, atol=1e-15)


def test_segment_frame_hand_value_and_origin():
    # m2 = 0, m3 = (0, 3, 0), m1 = (0, 1, 4):
    # tx = (0, 1, 0); tz = (0, 3, 0) x (0, 1, 4) = (12, 0, 0) -> (1, 0, 0); ty = tz x tx = (0, 0, 1)
    T = frames.segment_frame([0.0, 1.0, 4.0], [0.0, 0.0, 0.0], [0.0, 3.0, 0.0],
                             origin=[0.5, 0.5, 0.5])
    expected = np.array([[0.0, 0.0, 1.0, 0.5],
                         [1.0, 0.0, 0.0, 0.5],
                         [0.0, 1.0, 0.0, 0.5],
                         [0.0, 0.0, 0.0, 1.0]])
    np.testing.assert_allclose(T, expected, atol=1e-15)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(-1, 1), min_size=9, max_size=9))
def test_frames_are_right_handed_and_follow_the_formulas(xs):
    m1, m2, m3 = np.reshape(xs, (3, 3))
    a, b = m3 - m2, m1 - m2
    if np.linalg.norm(np.cross(a, b)) < 1e-6:
        return  # (nearly) collinear: covered by its own test
    for T in (frames.skeletal_frame(m1, m2, m3), frames.segment_frame(m1, m2, m3)):
        assert_rigid_frames(T)
        np.testing.assert_allclose(T[:3, 3], m2)
    Ts = frames.skeletal_frame(m1, m2, m3)
    n = np.cross(a, b) / np.linalg.norm(np.cross(a, b))
    np.testing.assert_allclose(Ts[:3, 0], n, atol=1e-9)                       # fx
    np.testing.assert_allclose(Ts[:3, 2], -a / np.linalg.norm(a), atol=1e-12)  # fz = m2 - m3
    Tg = frames.segment_frame(m1, m2, m3)
    np.testing.assert_allclose(Tg[:3, 0], a / np.linalg.norm(a), atol=1e-12)   # tx
    np.testing.assert_allclose(Tg[:3, 2], n, atol=1e-9)                        # tz
    assert Tg[:3, 1] @ b > 0                                                   # ty towards m1


def test_frames_vectorised_and_broadcast():
    rng = np.random.default_rng(0)
    m1, m2, m3 = rng.normal(size=(3, 50, 3))
    T = frames.segment_frame(m1, m2, m3)
    assert T.shape == (50, 4, 4)
    for n in (0, 17, 49):
        np.testing.assert_allclose(T[n], frames.segment_frame(m1[n], m2[n], m3[n]), atol=0)
    # One fixed landmark against a time series of the others.
    assert frames.skeletal_frame(m1, m2[0], m3).shape == (50, 4, 4)


def test_nan_and_collinear_frames():
    rng = np.random.default_rng(1)
    m1, m2, m3 = rng.normal(size=(3, 6, 3))
    m1[1, 2] = np.nan                           # missing marker
    m1[3] = m2[3] + 2 * (m3[3] - m2[3])         # collinear
    m1[4] = m2[4]                               # coincident
    with pytest.warns(RuntimeWarning, match="collinear or coincident in 2 of 6 frames") as rec:
        T = frames.skeletal_frame(m1, m2, m3)
    assert len(rec) == 1
    for n in (1, 3, 4):
        assert np.isnan(T[n, :3, :]).all()
        np.testing.assert_array_equal(T[n, 3], [0, 0, 0, 1])
    assert np.isfinite(T[[0, 2, 5]]).all()
    with warnings.catch_warnings():
        warnings.simplefilter("error")           # NaN alone is missing data, not a warning
        T = frames.segment_frame(m1[:3], m2[:3], m3[:3])
    assert np.isnan(T[1, :3]).all()
    T = frames.segment_frame(m1[0], m2[0], m3[0], origin=[np.nan, 0, 0])
    assert np.isnan(T[:3]).all()


def test_frame_bad_input():
    with pytest.raises(ShapeError, match=r"Expected `m3` to have shape \(\.\.\., 3\), got \(4, 2\)"):
        frames.segment_frame(np.zeros((4, 3)), np.zeros((4, 3)), np.zeros((4, 2)))
    with pytest.raises(MarkerlabError, match="do not broadcast"):
        frames.segment_frame(np.zeros((4, 3)), np.zeros((5, 3)), np.zeros((4, 3)))


# --- fit_pose ---------------------------------------------------------------------------------

def test_fit_pose_exact_recovery_any_number_of_markers():
    rng = np.random.default_rng(2)
    R, t = rigid(rng, 200)
    for M in (3, 4, 8, 70):         # 70: more markers than fit in a 62-bit seen-pattern code
        ref = rng.normal(scale=0.05, size=(M, 3))
        T, rms = frames.fit_pose(ref, place(R, t, ref), return_residual=True)
        assert T.shape == (200, 4, 4) and rms.shape == (200,)
        assert_rigid_frames(T)
        np.testing.assert_allclose(T[:, :3, :3], R, atol=1e-10)   # noise-free: rounding only
        np.testing.assert_allclose(T[:, :3, 3], t, atol=1e-10)
        assert rms.max() < 1e-12


def test_fit_pose_batch_axes():
    rng = np.random.default_rng(3)
    R, t = rigid(rng, 12)
    obs = place(R, t, CLUSTER).reshape(3, 4, 4, 3)
    T = frames.fit_pose(CLUSTER, obs)
    assert T.shape == (3, 4, 4, 4)
    np.testing.assert_allclose(T.reshape(12, 4, 4)[:, :3, :3], R, atol=1e-10)


def test_fit_pose_matches_scipy_align_vectors_with_noise_and_gaps():
    # Independent reference: scipy's Kabsch on the centred markers seen in each frame.
    rng = np.random.default_rng(4)
    ref = rng.normal(scale=0.05, size=(6, 3))
    R, t = rigid(rng, 30)
    obs = place(R, t, ref) + rng.normal(scale=2e-3, size=(30, 6, 3))
    for n in range(30):
        obs[n, rng.choice(6, size=rng.integers(0, 4), replace=False)] = np.nan
    T = frames.fit_pose(ref, obs)
    for n in range(30):
        seen = ~np.isnan(obs[n, :, 0])
        o, r = obs[n, seen], ref[seen]
        rot, _ = Rotation.align_vectors(o - o.mean(0), r - r.mean(0))
        np.testing.assert_allclose(T[n, :3, :3], rot.as_matrix(), atol=1e-9)  # same optimum
        np.testing.assert_allclose(T[n, :3, 3], o.mean(0) - rot.apply(r.mean(0)), atol=1e-9)


def test_fit_pose_missing_marker_equals_fit_without_it():
    rng = np.random.default_rng(5)
    R, t = rigid(rng, 100)
    obs = place(R, t, CLUSTER) + rng.normal(scale=1e-3, size=(100, 4, 3))
    obs[:, 2] = np.nan
    T_gap = frames.fit_pose(CLUSTER, obs)
    T_sub = frames.fit_pose(CLUSTER[[0, 1, 3]], obs[:, [0, 1, 3]])
    np.testing.assert_allclose(T_gap, T_sub, atol=1e-12)


def test_fit_pose_noise_matches_least_squares_theory():
    # With isotropic noise sigma on the observed markers, the small rotation error (body
    # frame) has covariance sigma^2 (sum_i |r_i|^2 I - r_i r_i^T)^-1 (r_i centred), and the
    # centroid error sigma^2 / M per axis. The measured mean squared errors over 20,000
    # frames must agree with those to within 10 % (statistical spread about 1 %).
    rng = np.random.default_rng(6)
    n, sigma = 20_000, 0.5e-3
    R, t = rigid(rng, n)
    obs = place(R, t, CLUSTER) + rng.normal(scale=sigma, size=(n, 4, 3))
    T, rms = frames.fit_pose(CLUSTER, obs, return_residual=True)
    omega = Rotation.from_matrix(np.swapaxes(R, 1, 2) @ T[:, :3, :3]).as_rotvec()
    r = CLUSTER - CLUSTER.mean(0)
    C = sigma**2 * np.linalg.inv((r**2).sum() * np.eye(3) - r.T @ r)
    assert np.mean((omega**2).sum(1)) == pytest.approx(np.trace(C), rel=0.1)
    c_err = T[:, :3, 3] + np.einsum("nij,j->ni", T[:, :3, :3], CLUSTER.mean(0)) - \
        (t + np.einsum("nij,j->ni", R, CLUSTER.mean(0)))
    assert np.mean((c_err**2).sum(1)) == pytest.approx(3 * sigma**2 / 4, rel=0.1)
    # Residual: E[sum of squares] = sigma^2 (3M - 6) for M markers -> rms^2 = sigma^2 * 6/4.
    assert np.mean(rms**2) == pytest.approx(sigma**2 * (3 * 4 - 6) / 4, rel=0.1)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(lambda q: np.linalg.norm(q) > .1),
       st.lists(st.floats(-5, 5), min_size=3, max_size=3),
       st.lists(st.booleans(), min_size=6, max_size=6))
def test_fit_pose_recovers_random_poses_with_missing_markers(q, t, drop):
    rng = np.random.default_rng(7)
    ref = rng.normal(scale=0.05, size=(6, 3))           # a generic 6-marker cluster
    R = Rotation.from_quat(q).as_matrix()
    obs = ref @ R.T + t + rng.normal(scale=1e-4, size=(6, 3))
    obs[np.array(drop)] = np.nan
    T = frames.fit_pose(ref, obs)
    if sum(not d for d in drop) < 3:
        assert np.isnan(T[:3]).all()
        return
    # Tolerance from least-squares theory for the markers seen (see the test above):
    # rotation error rms = sigma sqrt(trace(C)), centroid error rms = sigma sqrt(3 / k);
    # 6 times those is never exceeded by chance in practice.
    sigma, seen = 1e-4, ~np.array(drop)
    r = ref[seen] - ref[seen].mean(0)
    rot_rms = sigma * np.sqrt(np.trace(np.linalg.inv((r**2).sum() * np.eye(3) - r.T @ r)))
    angle = Rotation.from_matrix(R.T @ T[:3, :3]).magnitude()
    assert angle < 6 * rot_rms
    centroid_fit = T[:3, :3] @ ref[seen].mean(0) + T[:3, 3]
    centroid_true = R @ ref[seen].mean(0) + t
    assert np.linalg.norm(centroid_fit - centroid_true) < 6 * sigma * np.sqrt(3 / seen.sum())


def test_fit_pose_degenerate_frames_are_nan():
    rng = np.random.default_rng(8)
    ref = np.array([[0.0, 0, 0], [0.1, 0, 0], [0.2, 0, 0], [0.0, 0.1, 0]])  # 3 on a line
    R, t = rigid(rng, 4)
    obs = place(R, t, ref)
    obs[0, 3] = np.nan          # the three collinear remain
    obs[1, :2] = np.nan         # only two markers
    obs[2, 0, 1] = np.nan       # one coordinate missing: marker ignored, fit still fine
    T, rms = frames.fit_pose(ref, obs, return_residual=True)
    assert np.isnan(T[:2, :3]).all() and np.isnan(rms[:2]).all()
    np.testing.assert_array_equal(T[:2, 3], [[0, 0, 0, 1]] * 2)
    np.testing.assert_allclose(T[2:, :3, :3], R[2:], atol=1e-10)
    with pytest.raises(MarkerlabError, match="at least 3 markers"):
        frames.fit_pose(ref[:2], obs[:, :2])


def test_fit_pose_reflection_safe():
    # Observed markers are the mirror image of the planar reference plus noise: the
    # unconstrained least-squares orthogonal matrix is a reflection; fit_pose must return
    # a proper rotation.
    ref = np.array([[0.05, 0, 0], [0, 0.05, 0], [-0.05, -0.02, 0], [0.02, -0.05, 0]])
    rng = np.random.default_rng(9)
    mirrored = ref * [1, 1, -1] + rng.normal(scale=1e-3, size=(50, 4, 3))
    mirrored[:, :, 2] += 0.01 * ref[:, 0]          # tilt so the mirror is not exact
    T = frames.fit_pose(ref, mirrored)
    np.testing.assert_allclose(np.linalg.det(T[:, :3, :3]), 1.0, atol=1e-12)
    assert_rigid_frames(T)


def test_fit_pose_residual_flags_a_displaced_marker():
    rng = np.random.default_rng(10)
    R, t = rigid(rng, 3)
    obs = place(R, t, CLUSTER)
    obs[1, 0] += [0.02, 0, 0]                  # a marker knocked by 2 cm in frame 1
    T, rms = frames.fit_pose(CLUSTER, obs, return_residual=True)
    assert rms[0] < 1e-12 and rms[2] < 1e-12
    # The reported RMS is that of the fitted-vs-observed distances.
    fitted = np.einsum("ij,mj->mi", T[1, :3, :3], CLUSTER) + T[1, :3, 3]
    assert rms[1] == pytest.approx(np.sqrt(np.mean(np.sum((fitted - obs[1]) ** 2, -1))), rel=1e-12)
    assert 0.005 < rms[1] < 0.02


def test_fit_pose_bad_input():
    with pytest.raises(MarkerlabError, match="`reference` has 4 markers but `observed` has 3"):
        frames.fit_pose(CLUSTER, np.zeros((10, 3, 3)))
    with pytest.raises(ShapeError, match=r"`reference` to have shape \(M, 3\)"):
        frames.fit_pose(CLUSTER[None], np.zeros((10, 4, 3)))


def svd_fit(ref, obs):
    """Per-frame Kabsch with the reflection guard (numpy SVD), the textbook reference."""
    rc, oc = ref.mean(0), obs.mean(0)
    U, _, Vt = np.linalg.svd((obs - oc).T @ (ref - rc))
    R = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt
    return R, oc - R @ rc


@pytest.mark.parametrize("name", ["half_turns", "thin", "planar_triangle", "isotropic",
                                  "far_from_origin"])
def test_fit_pose_matches_svd_on_hard_configurations(name):
    rng = np.random.default_rng(11)
    n = 40
    ref = CLUSTER
    R, t = rigid(rng, n)
    noise = 1e-3
    if name == "half_turns":        # 180 deg rotations: quaternion scalar part 0
        axis = rng.normal(size=(n, 3))
        R = Rotation.from_rotvec(np.pi * axis / np.linalg.norm(axis, axis=1,
                                                               keepdims=True)).as_matrix()
    elif name == "thin":            # 0.1 mm across a 30 cm line: two nearly equal roots
        ref = np.array([[0, 0, 0], [0.1, 0, 0], [0.2, 1e-4, 0], [0.3, 0, 5e-5]])
        noise = 1e-6
    elif name == "planar_triangle":
        ref = np.array([[0.05, 0, 0], [0, 0.04, 0], [-0.05, -0.01, 0]])
    elif name == "isotropic":       # octahedron: all directions equally determined
        ref = 0.05 * np.vstack([np.eye(3), -np.eye(3)])
    elif name == "far_from_origin":  # 2 cm cluster 1 km from the lab origin
        ref, t, noise = 0.3 * CLUSTER, t + 1000.0, 1e-7
    obs = place(R, t, ref) + rng.normal(scale=noise, size=(n, len(ref), 3))
    T = frames.fit_pose(ref, obs)
    for k in range(n):
        R_ref, t_ref = svd_fit(ref, obs[k])
        # The same optimum; 1e-8 covers the SVD's own error for the thin cluster
        # (eps / relative gap of 2e-7), elsewhere both agree to 1e-13.
        tol = 1e-8 if name == "thin" else 1e-12
        np.testing.assert_allclose(T[k, :3, :3], R_ref, atol=tol)
        np.testing.assert_allclose(T[k, :3, 3], t_ref, atol=tol * max(1, np.abs(t).max()))


def test_fit_pose_reference_nan_row_and_coincident_observation():
    rng = np.random.default_rng(12)
    R, t = rigid(rng, 5)
    ref = np.vstack([CLUSTER, [np.nan, np.nan, np.nan]])    # a marker with no reference
    obs = place(R, t, np.nan_to_num(ref))
    T = frames.fit_pose(ref, obs)
    np.testing.assert_allclose(T, frames.fit_pose(CLUSTER, obs[:, :4]), atol=1e-13)
    obs[2, :4] = [1.0, 2.0, 3.0]                            # all seen markers at one point
    T = frames.fit_pose(ref, obs)
    assert np.isnan(T[2, :3]).all() and np.isfinite(T[[0, 1, 3, 4]]).all()


def test_fit_pose_many_markers_with_gaps():
    # More than 62 markers take the row-unique path for the seen patterns.
    rng = np.random.default_rng(13)
    ref = rng.normal(scale=0.1, size=(70, 3))
    R, t = rigid(rng, 30)
    obs = place(R, t, ref)
    obs[rng.random((30, 70)) < 0.5] = np.nan
    obs[3, 2:] = np.nan                               # two markers left: NaN
    T = frames.fit_pose(ref, obs)
    assert np.isnan(T[3, :3]).all()
    ok = np.arange(30) != 3
    np.testing.assert_allclose(T[ok, :3, :3], R[ok], atol=1e-10)
    np.testing.assert_allclose(T[ok, :3, 3], t[ok], atol=1e-10)


# Three 40 mm tags on a line (heel, fifth metatarsal, toe), each as its centre and corners:
# the kind of foot cluster a tag session has.
def _tag(cx):
    h = 0.02
    return [[cx, 0.0, 0.0], [cx - h, 0.0, -h], [cx + h, 0.0, -h], [cx + h, 0.0, h], [cx - h, 0.0, h]]


TAG_CLUSTER = np.array(_tag(0.0) + _tag(0.07) + _tag(0.31))


def _rotation_errors(ref, seen, rng, n=20_000, sigma=0.5e-3):
    """fit_pose's rotation errors (body-frame rotation vectors, (n, 3)) on `n` random poses of
    `ref` with isotropic noise `sigma`, from the markers `seen` only."""
    R, t = rigid(rng, n)
    obs = place(R, t, ref) + rng.normal(scale=sigma, size=(n,) + ref.shape)
    obs[:, ~seen] = np.nan
    T = frames.fit_pose(ref, obs)
    return Rotation.from_matrix(np.swapaxes(R, 1, 2) @ T[:, :3, :3]).as_rotvec()


@pytest.mark.parametrize("kept", [[0], [0, 1], [1, 2]])
def test_rotation_dilution_is_the_worst_axis_loss_of_precision(kept):
    # The dilution is sqrt(max eig(J_seen^-1 J_all)): along the direction where the seen markers
    # lose most, sd_seen / sd_all. Checked against fit_pose itself on 20,000 noisy frames per
    # case, projected on that direction (statistical spread about 1 %; tolerance 5 %).
    rng = np.random.default_rng(11)
    seen = np.zeros(15, bool)
    for k in kept:
        seen[5 * k:5 * k + 5] = True
    d = frames.rotation_dilution(TAG_CLUSTER, seen)
    omega_all = _rotation_errors(TAG_CLUSTER, np.ones(15, bool), rng)
    omega_seen = _rotation_errors(TAG_CLUSTER, seen, rng)
    j_all, j_seen = (frames._rotation_information(TAG_CLUSTER[m]) for m in (np.ones(15, bool), seen))
    # the direction w maximising (w' J_seen^-1 w) / (w' J_all^-1 w) is J_all u, u the leading
    # eigenvector of J_seen^-1 J_all; the ratio's square root there is the dilution
    vals, vecs = np.linalg.eig(np.linalg.solve(j_seen, j_all))
    w = j_all @ np.real(vecs[:, np.argmax(np.real(vals))])
    w /= np.linalg.norm(w)
    ratio = np.std(omega_seen @ w) / np.std(omega_all @ w)
    assert ratio == pytest.approx(d, rel=0.05)
    assert d > 1


def test_rotation_dilution_edge_cases():
    full = np.ones(15, bool)
    assert frames.rotation_dilution(TAG_CLUSTER, full) == pytest.approx(1.0)
    one_tag = np.zeros(15, bool)
    one_tag[10:] = True
    # one 40 mm tag of the three: over the limit the model applies (its toe tag: 8.8x)
    from kinematics.model import MAX_ROTATION_DILUTION

    assert MAX_ROTATION_DILUTION < frames.rotation_dilution(TAG_CLUSTER, one_tag) < 20
    two = np.zeros(15, bool)
    two[[0, 5]] = True                                   # 2 markers
    line = np.zeros(15, bool)
    line[[0, 5, 10]] = True                              # the three centres: collinear
    batch = frames.rotation_dilution(TAG_CLUSTER, np.stack([full, two, line, one_tag])[None])
    assert batch.shape == (1, 4)
    assert np.isinf(batch[0, 1]) and np.isinf(batch[0, 2])
    with pytest.raises(MarkerlabError, match="15 markers"):
        frames.rotation_dilution(TAG_CLUSTER, np.ones(4, bool))
