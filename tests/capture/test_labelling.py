"""Labelling identical markers: the lower-limb model's sphere set on synthetic subjects.

Blobs come from tests/capture/spheres_scene.py (default 4-camera rig, 0.3 px noise, body
occlusion, 3 % dropouts); each marker is moved off its site by a random 1 cm offset along the
skin, each cluster plate by 2 cm and turned by about 10 degrees, so that the subject differs
from the template.
A labelled sample is right when it lies within 10 mm of that marker's true position; it is
wrong when it lies within 10 mm of another marker.
"""

import warnings
from dataclasses import replace
from functools import cache

import numpy as np
import pytest

from capture.correspondence import FramePoints, reconstruct_frames
from capture.filtering import lowpass
from capture.gapfill import fill_gaps, gap_runs
from capture.labelling import (
    CalibratedLabeller,
    LabellingError,
    StaticLabellingError,
    StaticQuality,
    label_trial,
)
from capture.labelling_static import label_static
from capture.tracking3d import Tracks, link_tracks
from capture.trajectories import MarkerTrajectories
from kinematics.model import load_model
from tests.capture import spheres_scene as S

MODEL = load_model()
GROUPS = ("left", "right", "centre")


def _subject(seed=0, **kw):
    return dict(height=1.75, placement_sd=0.01, plate_turn_deg=10.0, seed=seed) | kw


def _observe(scene, seed, groups, drop=()):
    g = S.side_groups(scene.labels) if groups else None
    tables, ids = S.observe(S.rig(), scene, dropout=0.03, seed=seed, groups=g,
                            group_names=GROUPS if groups else ("spheres",))
    if drop:                                          # markers not worn
        gone = [scene.labels.index(k) for k in drop]
        keep = [~np.isin(i, gone) for i in ids]
        tables = [type(t)(t.frame[k], t.centres[k], t.group[k], None, t.groups, t.n_frames)
                  for t, k in zip(tables, keep)]
        ids = [i[k] for i, k in zip(ids, keep)]
    pts = reconstruct_frames(S.rig(), tables)
    return pts, ids


@cache
def _static(seed=0, groups=False, **kw):
    scene = S.sphere_scene(static=True, frames=10, **_subject(seed, **dict(kw)))
    pts, _ = _observe(scene, seed, groups)
    groups_of = {k: GROUPS[g] for k, g in zip(scene.labels, S.side_groups(scene.labels))} if groups else None
    tracks = link_tracks(pts)
    return scene, tracks, label_static(MODEL, tracks, forward=(1.0, 0.0, 0.0), marker_groups=groups_of)


@cache
def _walking(seed=0, groups=False, four_sphere_plates=False):
    scene, _, labeller = _static(seed, groups, four_sphere_plates=four_sphere_plates)
    walk = S.sphere_scene(frames=100, four_sphere_plates=four_sphere_plates, **_subject(seed))
    pts, ids = _observe(walk, seed + 100, groups)
    worn = [k for k in labeller.labels if k in walk.labels]
    traj, report = label_trial(labeller, link_tracks(pts), rate=walk.rate, labels=worn)
    return walk, pts, ids, traj, report


def _right_and_wrong(traj, scene):
    """(right (n_frames, n_labels), wrong (n_frames, n_labels)) over the labelled columns."""
    cols = [k for k, lab in enumerate(traj.labels) if lab in scene.labels]
    P = traj.positions[:, cols]
    truth = scene.positions[:, [scene.labels.index(traj.labels[k]) for k in cols]]
    d_own = np.linalg.norm(P - truth, axis=-1)
    d_all = np.linalg.norm(P[:, :, None] - scene.positions[:, None], axis=-1)
    nearest = d_all.argmin(axis=-1)
    own = np.array([scene.labels.index(traj.labels[k]) for k in cols])
    right = d_own < 0.01
    wrong = (d_all.min(axis=-1) < 0.01) & (nearest != own[None])
    return right, wrong


@pytest.mark.parametrize("kw", [dict(height=1.62), dict(height=1.88, static_heading_deg=20.0),
                                dict(height=1.75, position=(0.9, -0.2)), dict(groups=True),
                                dict(four_sphere_plates=True)],
                         ids=["short", "tall-turned-20deg", "elsewhere", "3-colour-groups",
                              "4-sphere-plates"])
def test_static_trial_is_labelled_from_the_template(kw):
    """The 4-sphere plates are parallelograms: the template's 3-sphere plate fits two of their
    triangles (turned half a turn); the one the posed template predicts is taken."""
    scene, tracks, labeller = _static(**kw)
    assert isinstance(labeller, CalibratedLabeller)
    assert set(labeller.labels) >= set(scene.labels) - {"SAC4", "RTH4", "LTH4", "RSH4", "LSH4"}
    assert labeller.missing == ()
    truth = scene.positions.mean(axis=0)
    for k, lab in enumerate(labeller.labels):
        if lab in scene.labels:
            # the static point is this marker's (within the reconstruction noise)
            assert np.linalg.norm(labeller.reference[k] - truth[scene.labels.index(lab)]) < 0.003, lab
    facing = np.deg2rad(kw.get("static_heading_deg", 0.0))
    assert labeller.forward @ [np.cos(facing), np.sin(facing), 0] > np.cos(np.deg2rad(8))
    assert all(rms < 0.03 for rms in labeller.static_rms.values())   # template vs subject, m


@pytest.mark.parametrize("groups", [False, True], ids=["one-colour", "3-colour-groups"])
@pytest.mark.parametrize("seed", [0, 1])
def test_walking_trial_labels(groups, seed):
    """The issue's figures: >= 99.5 % of measured samples right, no wrong label held > 2 frames,
    markers < 1 mm RMS after the pipeline's gap filling and 12 Hz low-pass."""
    walk, pts, ids, traj, report = _walking(seed, groups)
    truth = S.point_truth(pts, ids, walk)
    right, wrong = _right_and_wrong(traj, walk)
    cols = [walk.labels.index(k) for k in traj.labels if k in walk.labels]
    present = np.zeros((walk.n_frames, len(walk.labels)), bool)
    present[pts.frame[truth >= 0], truth[truth >= 0]] = True
    present = present[:, cols]                                # the markers' reconstructed samples
    assert (right & present).sum() / present.sum() >= 0.995   # measured 99.94-99.97 %
    runs = gap_runs(wrong)
    assert not len(runs[0]) or (runs[2] - runs[1]).max() <= 2  # measured: no wrong sample
    assert report.labelled_fraction >= 0.995
    assert report.n_samples == len(pts) and report.suspect == {}
    labelled = traj.select([k for k in traj.labels if k in walk.labels])
    smooth = lowpass(fill_gaps(labelled, max_gap=3), cutoff=12.0)
    err = np.linalg.norm(smooth.positions - walk.positions[:, [walk.labels.index(k) for k in labelled.labels]],
                         axis=-1)
    assert np.sqrt(np.nanmean(err ** 2)) < 1e-3               # metres (measured 0.79-0.80 mm)
    assert np.all(np.isfinite(labelled.residuals[~labelled.missing]))
    assert labelled.n_cameras[~labelled.missing].min() >= 2


def test_markers_outside_the_template_stay_unlabelled():
    """4-sphere plates: the 4th sphere of each plate is in no template; its tracks are *0, *1..."""
    walk, pts, ids, traj, report = _walking(0, four_sphere_plates=True)
    right, wrong = _right_and_wrong(traj, walk)
    assert wrong.sum() == 0
    stars = [k for k in traj.labels if k.startswith("*")]
    assert stars == [f"*{i}" for i in range(len(stars))] and report.unlabelled_tracks == len(stars)
    extra = [walk.labels.index(k) for k in ("SAC4", "RTH4", "LTH4", "RSH4", "LSH4")]
    truth = S.point_truth(pts, ids, walk)
    P = traj.select(stars).positions
    d = np.linalg.norm(P[:, :, None] - walk.positions[:, None], axis=-1)          # (F, stars, M)
    near = d.min(axis=-1) < 0.01
    on = d.argmin(axis=-1)
    # what is left unlabelled: the plates' 4th spheres (every sample of them), and ghosts
    assert (near & np.isin(on, extra)).sum() == np.isin(truth, extra).sum()
    assert (near & ~np.isin(on, extra)).sum() <= 0.005 * (truth >= 0).sum()


def test_unlabelled_points_written_to_c3d(tmp_path):
    walk, pts, ids, traj, report = _walking(0, four_sphere_plates=True)
    back = MarkerTrajectories.from_c3d(traj.to_c3d(tmp_path / "walk.c3d"))
    assert back.labels == traj.labels and "*0" in back.labels
    np.testing.assert_allclose(back.positions, traj.positions, atol=1e-5, equal_nan=True)


def test_hand_labels_instead_of_the_template():
    scene, tracks, labeller = _static(0)
    frame0 = {lab: scene.positions[0, k] for k, lab in enumerate(scene.labels)}
    by_hand = label_static(MODEL, tracks, hand_labels=frame0,
                           extra_segments={"RGTR": "thigh_r", "LGTR": "thigh_l"})
    assert set(by_hand.labels) == set(scene.labels)
    for k, lab in enumerate(by_hand.labels):
        np.testing.assert_allclose(by_hand.reference[k], labeller.reference[labeller.labels.index(lab)])
    as_traj = MarkerTrajectories(list(frame0), 50.0, np.array(list(frame0.values()))[None])
    again = label_static(MODEL, tracks, hand_labels=as_traj,
                         extra_segments={"RGTR": "thigh_r", "LGTR": "thigh_l"})
    np.testing.assert_array_equal(again.reference, by_hand.reference)


def test_hand_labels_need_their_segments():
    scene, tracks, _ = _static(0)
    frame0 = {lab: scene.positions[0, k] for k, lab in enumerate(scene.labels)}
    with pytest.warns(UserWarning, match="RGTR, LGTR|LGTR, RGTR|RGTR"):
        labeller = label_static(MODEL, tracks, hand_labels=frame0)
    assert "RGTR" not in labeller.labels


def test_static_with_markers_missing_names_the_segments():
    scene = S.sphere_scene(static=True, frames=10, **_subject(3))
    lost = ["LTH1", "LTH2", "LTH3", "LLFE", "LGTR"]
    pts, _ = _observe(scene, 3, False, drop=lost)
    with pytest.raises(StaticLabellingError, match=r"segment\(s\) thigh_l:\n  thigh_l: 1 of 6 markers found \(LMFE\)") as err:
        label_static(MODEL, link_tracks(pts))
    assert "hand_labels" in str(err.value) and "C3D" in str(err.value)


def test_static_subject_not_standing_names_the_segments():
    """The subject lying on the floor: the standing template fits no leg segment."""
    scene = S.sphere_scene(static=True, frames=10, **_subject(4))
    c = scene.positions.mean(axis=(0, 1))
    R = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])     # 90 deg about y
    lying = (scene.positions - c) @ R.T + [c[0], c[1], 0.15]
    pts, _ = _observe(replace(scene, positions=lying, capsules=[]), 4, False)
    with pytest.raises(StaticLabellingError, match="did not fit segment") as err:
        label_static(MODEL, link_tracks(pts))
    failed = str(err.value).split("segment(s) ")[1].split(":")[0].split(", ")
    assert len(failed) >= 3 and "hand_labels" in str(err.value)


def test_the_static_trial_itself_is_labelled_by_label_trial():
    scene, tracks, labeller = _static(1, groups=True)
    traj, report = label_trial(labeller, tracks, rate=scene.rate)
    right, wrong = _right_and_wrong(traj, scene)
    assert wrong.sum() == 0 and report.labelled_fraction == 1.0
    assert right.sum() == len(tracks.points)


def test_static_trial_where_the_subject_walks():
    walk, pts, _, _, _ = _walking(0)
    with pytest.raises(StaticLabellingError, match="did not stand still"):
        label_static(MODEL, link_tracks(pts))


def test_swapped_tracks_are_split_and_relabelled():
    """Tracks handed over swapped: RTH1 and RTH2 exchange tracks from frame 50, as a tracker
    would when the two crossed; the labeller splits both and labels every sample right."""
    walk = S.sphere_scene(frames=100, **_subject(0))
    _, _, labeller = _static(0)
    worn = [k for k in labeller.labels if k in walk.labels]
    M = len(walk.labels)
    f, m = np.meshgrid(np.arange(walk.n_frames), np.arange(M), indexing="ij")
    f, m = f.ravel(), m.ravel()
    pts = FramePoints.from_arrays(f, walk.positions[f, m], n_frames=walk.n_frames)
    track = m.copy()
    a, b = walk.labels.index("RTH1"), walk.labels.index("RTH2")
    late = f >= 50
    track[late & (m == a)], track[late & (m == b)] = b, a
    tracks = Tracks(pts, track, np.zeros(M, np.int64), np.full(M, walk.n_frames), np.full(M, walk.n_frames),
                    np.zeros(M, np.int64))
    traj, report = label_trial(labeller, tracks, rate=walk.rate, labels=worn)
    right, wrong = _right_and_wrong(traj, walk)
    assert wrong.sum() == 0 and right.all()
    assert report.swaps_corrected >= 2 and report.labelled_fraction == 1.0


def test_only_worn_labels_are_given():
    walk, pts, ids, traj, report = _walking(0)
    for lab in ("LMFE", "RMFE", "LMMA", "RMMA"):                # static only
        assert lab in traj.labels and traj.missing[:, traj.index(lab)].all()
    assert report.coverage["RASI"] > 0.9
    _, tracks, labeller = _static(0)
    with pytest.raises(LabellingError, match="not the labeller's"):
        label_trial(labeller, tracks, rate=50.0, labels=["RASI", "XYZ1"])


def test_bad_input():
    _, tracks, labeller = _static(0)
    with pytest.raises(LabellingError, match="CalibratedLabeller"):
        label_trial(None, tracks, rate=50.0)
    with pytest.raises(LabellingError, match="Tracks"):
        label_static(MODEL, tracks.points)
    with pytest.raises(LabellingError, match="gate"):
        label_trial(labeller, tracks, rate=50.0, gate=0.0)
    with pytest.raises(LabellingError, match="colour group 'blue'"):
        label_static(MODEL, tracks, marker_groups={"RASI": "blue"})
    with pytest.raises(LabellingError, match="horizontal"):
        label_static(MODEL, tracks, forward=(0.0, 0.0, 1.0))


def _wrong_labels(labeller, scene, tol=0.01):
    """Labels whose static point is not that marker's (within `tol` metres of another's)."""
    truth = scene.positions.mean(axis=0)
    out = []
    for k, lab in enumerate(labeller.labels):
        if lab in scene.labels and np.isfinite(labeller.reference[k, 0]):
            d = np.linalg.norm(truth - labeller.reference[k], axis=1)
            if scene.labels[d.argmin()] != lab or d.min() > tol:
                out.append(lab)
    return out


def _static_far(seed, sd, turn):
    scene = S.sphere_scene(static=True, frames=10, height=1.75, placement_sd=sd, plate_turn_deg=turn, seed=seed)
    pts, _ = _observe(scene, seed, False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)            # doubtful labellings are warned of
        return scene, label_static(MODEL, link_tracks(pts))


@pytest.mark.parametrize("seed", range(6))
def test_markers_far_from_the_template(seed):
    """Landmarks 1.5 cm and plates 3 cm and 15 degrees off the template's sites (random, per
    subject): every marker labelled right, and the labelling sure of itself (measured: 58 of 60
    subjects right and sure, one right but doubtful, one wrong and reported doubtful)."""
    scene, labeller = _static_far(seed, 0.015, 15.0)
    assert _wrong_labels(labeller, scene) == [] and labeller.missing == ()
    q = labeller.quality
    assert q.sure and q.source == "template" and set(q.landmark_rms) == set(MODEL.segments)
    assert max(q.landmark_rms.values()) < 0.03                 # m (the limit of a sure labelling)
    assert min(q.margin.values()) > 0.005 and set(q.margin) <= set(labeller.labels)
    assert max(abs(v) for v in q.static_angles.values()) < 60.0
    assert "within" in q.summary() and q.as_dict()["sure"] is True


def test_wrong_static_labels_are_reported():
    """Landmarks 2.5 cm and plates 5 cm and 25 degrees off the template's sites: some subjects
    are labelled wrongly, and each of those is reported doubtful, with a warning (measured: 10
    of 20 wrong, all doubtful; 7 of the 10 right ones doubtful as well)."""
    wrong = 0
    for seed in (1, 3, 8, 9):                                  # subjects the template misses
        scene, labeller = _static_far(seed, 0.025, 25.0)
        if _wrong_labels(labeller, scene):
            wrong += 1
            assert not labeller.quality.sure, seed
            assert "Doubtful" in labeller.quality.summary() and "hand" in labeller.quality.summary()
    assert wrong >= 3
    scene = S.sphere_scene(static=True, frames=10, height=1.75, placement_sd=0.025, plate_turn_deg=25.0, seed=3)
    pts, _ = _observe(scene, 3, False)
    with pytest.warns(UserWarning, match="Doubtful"):
        label_static(MODEL, link_tracks(pts))


def test_a_wrong_static_label_is_suspected_in_the_walking_trial():
    """A subject whose static trial the template labels wrongly (landmarks 2.5 cm off): in the
    walking trial the wrongly labelled marker rides on its segment unlabelled, while its label
    is rarely found, and the report names the label."""
    kw = dict(height=1.75, placement_sd=0.025, plate_turn_deg=25.0, seed=1)
    scene, labeller = _static_far(1, 0.025, 25.0)
    wrong = _wrong_labels(labeller, scene)
    assert wrong
    walk = S.sphere_scene(frames=100, **kw)
    pts, _ = _observe(walk, 101, False)
    worn = [k for k in labeller.labels if k in walk.labels]
    with pytest.warns(UserWarning, match="static trial may have"):
        traj, report = label_trial(labeller, link_tracks(pts), rate=walk.rate, labels=worn)
    assert report.suspect and set(report.suspect) <= set(wrong)   # measured: RGTR (wrong: RGTR)
    assert "static trial" in next(iter(report.suspect.values()))
    assert report.as_dict()["suspect"] == dict(report.suspect)


def test_tags_mixed_with_spheres():
    """Cluster plates of ArUco tags (labelled by their ids, given as fixed) and spheres on the
    landmarks: the spheres are labelled from the template and the tags' places, in the static and
    the walking trial (tags lost in 10 % of the frames)."""
    from synthetic_images.subject import CLUSTERS

    plates = [lab for labs in CLUSTERS.values() for lab in labs]
    kw = _subject(1)
    scene = S.sphere_scene(static=True, frames=10, **kw)
    pts, _ = _observe(scene, 1, False, drop=plates)
    tags = {lab: scene.positions[:, scene.labels.index(lab)].mean(axis=0) for lab in plates}
    labeller = label_static(MODEL, link_tracks(pts), fixed=tags)
    assert labeller.fixed == tuple(plates) and labeller.missing == () and labeller.quality.sure
    assert _wrong_labels(labeller, scene, tol=0.003) == []
    walk = S.sphere_scene(frames=100, **kw)
    wp, ids = _observe(walk, 101, False, drop=plates)
    rng = np.random.default_rng(1)
    seen = rng.random((walk.n_frames, 1)) >= 0.1
    fixed = MarkerTrajectories(plates, walk.rate, np.stack(
        [np.where(seen, walk.positions[:, walk.labels.index(lab)], np.nan) for lab in plates], axis=1))
    worn = [k for k in labeller.labels if k in walk.labels]
    traj, report = label_trial(labeller, link_tracks(wp), rate=walk.rate, labels=worn, fixed=fixed)
    np.testing.assert_array_equal(traj.select(plates).positions, fixed.positions)   # the tags as given
    spheres = traj.select([k for k in worn if k not in plates])
    right, wrong = _right_and_wrong(spheres, walk)
    runs = gap_runs(wrong)
    assert not len(runs[0]) or (runs[2] - runs[1]).max() <= 2
    assert report.n_samples == len(wp) and report.labelled_fraction >= 0.995
    with pytest.raises(LabellingError, match="fixed"):
        label_trial(labeller, link_tracks(wp), rate=walk.rate, fixed=[1, 2])


def test_static_quality_of_hand_labels():
    scene, tracks, _ = _static(0)
    frame0 = {lab: scene.positions[0, k] for k, lab in enumerate(scene.labels)}
    by_hand = label_static(MODEL, tracks, hand_labels=frame0, extra_segments={"RGTR": "thigh_r", "LGTR": "thigh_l"})
    assert by_hand.quality == StaticQuality("hand_labels") and by_hand.quality.sure
    assert "hand" in by_hand.quality.summary()
