"""Tag detection: rendered tags (exact truth), OpenCV's tutorial photos and AprilTag's test photos."""

import re

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from capture.detection import (
    ArucoDetections,
    TagDetector,
    detect_aruco,
    dictionary_name,
    get_dictionary,
    labelled_points,
    points_from_detections,
    tag_centres,
    tag_point_labels,
)
from kinematics.validation import MarkerlabError
from synthetic_images.exact import (
    homography_to,
    random_tag_corners,
    render_tags,
    tag_bits,
    tag_corners,
)
from tests.data import shared_data

DICT = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_6X6_250)


def _render(rng, ids, width=40, size=(480, 360), inverted=()):
    """Tags side by side in equal cells; the cells of `inverted` tags are drawn in negative
    (a light-on-dark tag on a dark surround)."""
    tags, truth = [], {}
    n = len(ids)
    for k, tag in enumerate(ids):
        centre = (size[0] * (k + 0.5) / n, size[1] / 2 + rng.uniform(-20, 20))
        H = homography_to(random_tag_corners(rng, centre, width))
        tags.append((tag_bits(DICT, tag), H))
        truth[tag] = tag_corners(H)
    img = render_tags(size, tags)
    for k, tag in enumerate(ids):
        if tag in inverted:
            x0, x1 = int(size[0] * k / n), int(size[0] * (k + 1) / n)
            img[:, x0:x1] = 255 - img[:, x0:x1]
    img = img * 0.8 + 25 + rng.normal(0, 1.5, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8), truth


def test_detect_aruco_on_rendered_tags_is_accurate():
    rng = np.random.default_rng(0)
    img, truth = _render(rng, [3, 17, 42, 101])
    det = detect_aruco(img, "DICT_6X6_250")
    assert isinstance(det, ArucoDetections)
    assert det.ids.tolist() == [3, 17, 42, 101]          # ascending
    assert det.corners.shape == (4, 4, 2) and det.corners.dtype == np.float64
    err = det.corners - np.array([truth[i] for i in det.ids])
    assert np.sqrt((err ** 2).sum(-1).mean()) <= 0.08    # px RMS, edge fit on exact renders
    # the other refinements run and are within a pixel
    for refine in ("subpix", "none"):
        other = detect_aruco(img, "DICT_6X6_250", refine=refine)
        assert other.ids.tolist() == det.ids.tolist()
        assert np.abs(other.corners - det.corners).max() < 1.6


def test_bgr_image_and_dictionary_forms_agree():
    rng = np.random.default_rng(1)
    img, _ = _render(rng, [5, 9])
    bgr = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    a = detect_aruco(img, "DICT_6X6_250")
    for d in ("6x6_250", cv2.aruco.DICT_6X6_250, DICT):
        b = detect_aruco(bgr, d)
        np.testing.assert_allclose(a.corners, b.corners, atol=1e-9)
    assert dictionary_name(DICT) == "DICT_6X6_250"
    assert dictionary_name("apriltag_36h11") == "DICT_APRILTAG_36H11"


def test_inverted_tags_only_when_asked():
    rng = np.random.default_rng(2)
    img, truth = _render(rng, [7, 8], width=50, inverted=(8,))
    assert detect_aruco(img, "DICT_6X6_250").ids.tolist() == [7]
    det = detect_aruco(img, "DICT_6X6_250", inverted=True)
    assert det.ids.tolist() == [7, 8]
    err = det.corners[1] - truth[8]
    assert np.sqrt((err ** 2).sum(-1).mean()) <= 0.1


def test_detect_in_regions_matches_full_frame():
    rng = np.random.default_rng(3)
    img, truth = _render(rng, [1, 2, 3], size=(600, 300))
    det = TagDetector("DICT_6X6_250")
    full = det.detect(img)
    boxes = [(c[:, 0].min() - 20, c[:, 1].min() - 20, c[:, 0].max() + 20, c[:, 1].max() + 20)
             for c in full.corners[:2]]
    boxes.append(boxes[0])                                   # overlapping boxes: tag kept once
    part = det.detect(img, regions=boxes)
    assert part.ids.tolist() == [1, 2]
    np.testing.assert_allclose(part.corners, full.corners[:2], atol=1e-6)


def test_bad_input_is_reported():
    img = np.zeros((50, 50), np.uint8)
    with pytest.raises(MarkerlabError, match="Unknown tag dictionary 'DICT_9X9_1'"):
        detect_aruco(img, "DICT_9X9_1")
    with pytest.raises(MarkerlabError, match="refine"):
        detect_aruco(img, "DICT_6X6_250", refine="magic")
    with pytest.raises(MarkerlabError, match="grey .* or BGR"):
        detect_aruco(np.zeros((4, 5, 6, 7)), "DICT_6X6_250")
    with pytest.raises(MarkerlabError, match="finite"):
        detect_aruco(np.full((20, 20), np.nan), "DICT_6X6_250")
    with pytest.raises(MarkerlabError, match="dictionary"):
        get_dictionary(3.5)
    assert len(detect_aruco(img, "DICT_6X6_250")) == 0


# --- OpenCV's tutorial photos: gold values from opencv/opencv modules/objdetect/test/test_aruco_tutorial.cpp

SINGLE = {40: [359, 310, 404, 310, 410, 350, 362, 350], 98: [427, 255, 469, 256, 477, 289, 434, 288],
          62: [233, 273, 190, 273, 196, 241, 237, 241], 23: [298, 185, 334, 186, 335, 212, 297, 211],
          124: [425, 163, 430, 186, 394, 186, 390, 162], 203: [195, 155, 230, 155, 227, 178, 190, 178]}
CHARUCO = [[268, 77, 290, 80, 286, 97, 263, 94], [360, 90, 382, 93, 379, 111, 357, 108],
           [211, 106, 233, 109, 228, 127, 205, 123], [306, 120, 328, 124, 325, 142, 302, 138],
           [402, 135, 425, 139, 423, 157, 400, 154], [247, 152, 271, 155, 267, 174, 242, 171],
           [347, 167, 371, 171, 369, 191, 344, 187], [185, 185, 209, 189, 203, 210, 178, 206],
           [288, 201, 313, 206, 309, 227, 284, 223], [393, 218, 418, 222, 416, 245, 391, 241],
           [223, 240, 250, 244, 244, 268, 217, 263], [333, 258, 359, 262, 356, 286, 329, 282],
           [152, 281, 179, 285, 171, 312, 143, 307], [267, 300, 294, 305, 289, 331, 261, 327],
           [383, 319, 410, 324, 408, 351, 380, 347], [194, 347, 223, 352, 216, 382, 186, 377],
           [315, 368, 345, 373, 341, 403, 310, 398]]
OCCLUSION_IDS = [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 12, 15]
OCCLUSION = [[301, 57, 322, 62, 317, 79, 295, 73], [391, 80, 413, 85, 408, 103, 386, 97],
             [242, 79, 264, 85, 256, 102, 234, 96], [334, 103, 357, 109, 352, 126, 329, 121],
             [428, 129, 451, 134, 448, 152, 425, 146], [274, 128, 296, 134, 290, 153, 266, 147],
             [371, 154, 394, 160, 390, 180, 366, 174], [208, 155, 232, 161, 223, 181, 199, 175],
             [309, 182, 333, 188, 327, 209, 302, 203], [411, 210, 436, 216, 432, 238, 407, 231],
             [241, 212, 267, 219, 258, 242, 232, 235], [167, 244, 194, 252, 183, 277, 156, 269],
             [202, 314, 230, 322, 220, 349, 191, 341]]
GRID = [[252, 74, 286, 81, 274, 102, 238, 95], [295, 82, 330, 89, 319, 111, 282, 104],
        [338, 91, 375, 99, 365, 121, 327, 113], [383, 100, 421, 107, 412, 130, 374, 123],
        [429, 109, 468, 116, 461, 139, 421, 132], [235, 100, 270, 108, 257, 130, 220, 122],
        [279, 109, 316, 117, 304, 140, 266, 133], [324, 119, 362, 126, 352, 150, 313, 143],
        [371, 128, 410, 136, 400, 161, 360, 152], [418, 139, 459, 145, 451, 170, 410, 163],
        [216, 128, 253, 136, 239, 161, 200, 152], [262, 138, 300, 146, 287, 172, 248, 164],
        [309, 148, 349, 156, 337, 183, 296, 174], [358, 158, 398, 167, 388, 194, 346, 185],
        [407, 169, 449, 176, 440, 205, 397, 196], [196, 158, 235, 168, 218, 195, 179, 185],
        [243, 170, 283, 178, 269, 206, 228, 197], [293, 180, 334, 190, 321, 218, 279, 209],
        [343, 192, 385, 200, 374, 230, 330, 220], [395, 203, 438, 211, 429, 241, 384, 233],
        [174, 192, 215, 201, 197, 231, 156, 221], [223, 204, 265, 213, 249, 244, 207, 234],
        [275, 215, 317, 225, 303, 257, 259, 246], [327, 227, 371, 238, 359, 270, 313, 259],
        [381, 240, 426, 249, 416, 282, 369, 273], [151, 228, 193, 238, 173, 271, 130, 260],
        [202, 241, 245, 251, 228, 285, 183, 274], [255, 254, 300, 264, 284, 299, 238, 288],
        [310, 267, 355, 278, 342, 314, 295, 302], [366, 281, 413, 290, 402, 327, 353, 317],
        [125, 267, 168, 278, 147, 314, 102, 303], [178, 281, 223, 293, 204, 330, 157, 317],
        [233, 296, 280, 307, 263, 346, 214, 333], [291, 310, 338, 322, 323, 363, 274, 349],
        [349, 325, 399, 336, 386, 378, 335, 366]]


def _tutorial_dict(folder):
    fs = cv2.FileStorage(str(folder / "tutorial_dict.yml"), cv2.FILE_STORAGE_READ)
    d = cv2.aruco.Dictionary()
    d.readDictionary(fs.root())
    return d


def _tutorial_cases():
    return [("singlemarkersoriginal.jpg", "DICT_6X6_250", SINGLE),
            ("choriginal.jpg", "DICT_6X6_250", dict(enumerate(CHARUCO))),
            ("chocclusion_original.jpg", "DICT_6X6_250", dict(zip(OCCLUSION_IDS, OCCLUSION))),
            ("gboriginal.jpg", "tutorial", dict(enumerate(GRID)))]


@pytest.mark.parametrize("name,dictionary,gold", _tutorial_cases(), ids=lambda v: v if isinstance(v, str) else "")
def test_tutorial_photos_ids_and_corners(name, dictionary, gold):
    folder = shared_data("opencv_aruco_charuco_tutorial")
    if dictionary == "tutorial":
        dictionary = _tutorial_dict(folder)
    img = cv2.imread(str(folder / name))
    ref = np.array([np.reshape(gold[k], (4, 2)) for k in sorted(gold)], float)
    # OpenCV's polygon corners (refine="none") are what the gold values record: within 1 px
    raw = detect_aruco(img, dictionary, refine="none")
    assert raw.ids.tolist() == sorted(gold)
    assert np.abs(raw.corners - ref).max() <= 1.0 + 1e-6
    # Edge-fitted corners: same ids; they sit about half a pixel outside the gold ones, whose
    # polygon runs through the centres of the tag's outermost dark pixels.
    det = detect_aruco(img, dictionary)
    assert det.ids.tolist() == sorted(gold)
    diff = det.corners - ref
    outward = ref - ref.mean(1, keepdims=True)
    outward /= np.linalg.norm(outward, axis=-1, keepdims=True)
    radial = (diff * outward).sum(-1)
    assert 0.2 < radial.mean() < 0.8
    tangential = np.abs(diff[..., 0] * outward[..., 1] - diff[..., 1] * outward[..., 0])
    assert tangential.mean() < 0.6
    assert np.abs(diff).max() < 2.0


def _layout_rms(det, board, separation_free=False):
    obj = np.array(board.getObjPoints())[..., :2]
    ids = np.array(board.getIds()).ravel()
    rows = [int(np.flatnonzero(ids == i)[0]) for i in det.ids]
    src = obj[rows].reshape(-1, 2)
    dst = det.corners.reshape(-1, 2)
    H, _ = cv2.findHomography(src, dst, 0)
    proj = cv2.perspectiveTransform(src[None], H)[0]
    return np.sqrt(((proj - dst) ** 2).sum(-1).mean())


@pytest.mark.parametrize("name", ["choriginal.jpg", "chocclusion_original.jpg"])
def test_edge_fit_matches_the_printed_board_layout_better(name):
    """The ChArUco board is flat with known marker positions: a homography fits the corners."""
    folder = shared_data("opencv_aruco_charuco_tutorial")
    img = cv2.imread(str(folder / name))
    board = cv2.aruco.CharucoBoard((5, 7), 0.04, 0.02, DICT)
    rms = {r: _layout_rms(detect_aruco(img, DICT, refine=r), board) for r in ("none", "subpix", "edges")}
    assert rms["edges"] < 0.55                                 # px; measured 0.43 / 0.51
    assert rms["edges"] < 0.65 * min(rms["none"], rms["subpix"])  # OpenCV: 0.86 .. 1.02


def test_gridboard_layout_with_fitted_separation():
    from scipy.optimize import minimize_scalar

    folder = shared_data("opencv_aruco_charuco_tutorial")
    d = _tutorial_dict(folder)
    img = cv2.imread(str(folder / "gboriginal.jpg"))

    def best(refine):
        det = detect_aruco(img, d, refine=refine)
        res = minimize_scalar(lambda s: _layout_rms(det, cv2.aruco.GridBoard((5, 7), 0.04, s, d)),
                              bounds=(0.005, 0.013), method="bounded")
        return res.fun

    edges, sub = best("edges"), best("subpix")
    assert edges < 0.5 and edges < 0.75 * sub                 # measured 0.38 vs 0.63


# --- AprilTag's test photos (apriltag C library detections, tag36h11)

def _read_apriltag_reference(path):
    out = []
    for line in path.read_text().splitlines():
        nums = [float(v) for v in re.findall(r"-?\d+(?:\.\d+)?", line)]
        if len(nums) == 9:
            out.append((int(nums[0]), np.reshape(nums[1:], (4, 2))))
    return out


def test_apriltag_photos():
    folder = shared_data("apriltag_test")
    matched = total = 0
    errors = []
    for jpg in sorted(folder.glob("*.jpg")):
        ref = _read_apriltag_reference(jpg.with_suffix(".txt"))
        img = cv2.imread(str(jpg))
        det = detect_aruco(img, "DICT_APRILTAG_36h11")
        assert set(det.ids.tolist()) == {0}                     # every Swarmathon cube is tag 0
        # apriltag's corners: (x, y) 0.5 px off OpenCV's pixel-centre origin, and in the order
        # OpenCV's corners 1, 0, 3, 2 (the tag frame is mirrored and rotated).
        ours = det.corners[:, [1, 0, 3, 2]] + 0.5
        for tag, corners in ref:
            assert tag == 0
            total += 1
            d = np.abs(ours - corners).max(axis=(1, 2))
            if len(d) and d.min() < 3.0:
                matched += 1
                errors.append(np.linalg.norm(ours[d.argmin()] - corners, axis=-1))
    assert total == 47                                          # 12 + 25 + 10 reference tags
    assert matched >= 32                                        # README: 34 of 47 (OpenCV finds 42)
    assert np.median(errors) < 0.8                              # px; OpenCV SUBPIX: 1.3 .. 1.5


# --- labelled points

def test_labelled_points_centre_is_diagonal_intersection():
    rng = np.random.default_rng(4)
    img, truth = _render(rng, [10, 11, 12], width=60)
    det = detect_aruco(img, "DICT_6X6_250")
    pts = labelled_points(det, {"RTH1": 10, "RTH2": 11, "RTH3": 99})
    assert set(pts) == {"RTH1", "RTH1_c0", "RTH1_c1", "RTH1_c2", "RTH1_c3",
                        "RTH2", "RTH2_c0", "RTH2_c1", "RTH2_c2", "RTH2_c3"}
    H = homography_to(truth[10])
    centre = H @ [0.5, 0.5, 1]
    np.testing.assert_allclose(pts["RTH1"], centre[:2] / centre[2], atol=0.08)
    np.testing.assert_allclose(pts["RTH1_c2"], truth[10][2], atol=0.15)


def test_points_from_detections_batched_with_padding_and_duplicates():
    corners = np.array([[[0.0, 0], [2, 0], [2, 2], [0, 2]], [[10, 10], [12, 10], [12, 12], [10, 12]]])
    ids = np.array([[5, 6], [6, -1], [6, 6]])               # frame 2 sees tag 6 twice: ambiguous
    c = np.broadcast_to(corners, (3, 2, 4, 2))
    labels = ["A", "A_c1", "B", "B_c3", "colour_red"]
    out = points_from_detections(ids, c, {"A": 5, "B": 6}, labels)
    assert out.shape == (3, 5, 2)
    np.testing.assert_allclose(out[0, 0], [1, 1])
    np.testing.assert_allclose(out[0, 1], [2, 0])
    np.testing.assert_allclose(out[0, 2], [11, 11])
    np.testing.assert_allclose(out[1, 2], [1, 1])           # tag 6 in slot 0 of frame 1
    assert np.isnan(out[1, :2]).all() and np.isnan(out[2, 2:4]).all() and np.isnan(out[:, 4]).all()
    assert tag_point_labels({"A": 5}) == ["A", "A_c0", "A_c1", "A_c2", "A_c3"]
    with pytest.raises(MarkerlabError, match="given to two markers"):
        points_from_detections(ids, c, {"A": 5, "B": 5}, labels)


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(-0.3, 0.3), min_size=8, max_size=8))
def test_centre_is_the_image_of_the_tag_centre(jitter):
    corners = np.array([[0.0, 0], [1, 0], [1, 1], [0, 1]]) * 50 + 100 + np.reshape(jitter, (4, 2)) * 50
    H = homography_to(corners)
    c = H @ [0.5, 0.5, 1]
    np.testing.assert_allclose(tag_centres(corners), c[:2] / c[2], atol=1e-6)
    assert np.isnan(tag_centres(np.full((4, 2), np.nan))).all()


@settings(max_examples=40, deadline=None)
@given(st.lists(st.integers(0, 6), min_size=0, max_size=6), st.integers(0, 2 ** 32 - 1))
def test_batched_points_agree_with_labelled_points(ids, seed):
    rng = np.random.default_rng(seed)
    corners = rng.uniform(0, 100, (len(ids), 4, 2))
    det = ArucoDetections(np.array(ids, int), corners)
    marker_set = {"A": 0, "B": 3, "C": 5}
    labels = tag_point_labels(marker_set)
    batched = points_from_detections(det.ids[None], det.corners[None], marker_set, labels)[0]
    single = labelled_points(det, marker_set)
    for j, lab in enumerate(labels):
        if lab in single:
            np.testing.assert_allclose(batched[j], single[lab], atol=1e-9)
        else:
            assert np.isnan(batched[j]).all()


# ---------------------------------------------------------------------------
# small tags: decoding parameters and upsampled regions
# ---------------------------------------------------------------------------

DICT_4 = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)


def _small_tags(seed, width, n=16, size=(480, 240)):
    """`n` tags about `width` px wide (tilted up to 0.5 rad) on a blurred, noisy render, as in
    the rendered sessions (blur sigma 0.6 px, noise sigma 2 grey levels); true corners and a
    search box (10 px margin) per tag."""
    rng = np.random.default_rng(seed)
    tags, truth, boxes = [], {}, []
    for k in range(n):
        centre = (30 + (k % 8) * 58 + rng.uniform(-3, 3), 60 + (k // 8) * 120 + rng.uniform(-3, 3))
        c = random_tag_corners(rng, centre, width, tilt=0.5)
        tags.append((tag_bits(DICT_4, k), homography_to(c)))
        truth[k] = c
        boxes.append((c[:, 0].min() - 10, c[:, 1].min() - 10, c[:, 0].max() + 11, c[:, 1].max() + 11))
    img = cv2.GaussianBlur(render_tags(size, tags, supersample=4, margin=0.3) * 0.8 + 25, (0, 0), 0.6)
    img = np.clip(np.rint(img + rng.normal(0, 2, img.shape)), 0, 255).astype(np.uint8)
    return img, truth, boxes


@pytest.fixture(scope="module")
def small_tags():
    return [_small_tags(seed, 14) for seed in range(3)]


def test_small_tags_found_by_upsampled_regions(small_tags):
    opencv = TagDetector(DICT_4, parameters=cv2.aruco.DetectorParameters(), upsample_below=0)
    plain = TagDetector(DICT_4, upsample_below=0)          # markerlab's decoding parameters
    up = TagDetector(DICT_4)                               # upsamples below 22 px
    n = {"opencv": 0, "plain": 0, "up": 0}
    for img, truth, boxes in small_tags:
        sizes = [14.0] * len(boxes)
        found = {}
        for key, det in (("opencv", opencv), ("plain", plain), ("up", up)):
            found[key] = det.detect(img, regions=boxes, tag_sizes=sizes)
            ids = found[key].ids.tolist()
            assert set(ids) <= set(truth)                      # no false ids
            err = np.array([found[key].corners[i] - truth[t] for i, t in enumerate(ids)])
            # edge fit on the original image: every corner of a 14 px tag within 0.5 px
            assert np.abs(err).max() < 0.5
            assert np.sqrt((err ** 2).sum(-1).mean()) < 0.2
            n[key] += len(ids)
        assert set(found["plain"].ids.tolist()) <= set(found["up"].ids.tolist())
    # 3 x 16 tags: OpenCV's parameters 40, markerlab's 46, upsampled all 48
    assert n["up"] == 48 and n["plain"] <= 47 and n["opencv"] <= 43


def test_upsampled_corners_are_mapped_back_without_bias():
    # OpenCV's polygon corners (no refinement) from a 2x resize: cv2.resize's destination pixel
    # x' samples x = (x' + 0.5) / 2 - 0.5; mapping with x' / 2 would shift every corner -0.25 px
    errs = {}
    for below in (0, 100):
        det = TagDetector(DICT_4, refine="none", upsample_below=below)
        e = []
        for seed in range(3):
            img, truth, boxes = _small_tags(10 + seed, 24)
            found = det.detect(img, regions=boxes, tag_sizes=[24] * len(boxes))
            assert len(found) == 16
            e += [found.corners[i] - truth[t] for i, t in enumerate(found.ids.tolist())]
        errs[below] = np.array(e).reshape(-1, 2)
    assert np.abs(errs[100].mean(0)).max() < 0.08
    assert np.abs(errs[0].mean(0)).max() < 0.08
    # single region (no mosaic) takes the same mapping
    img, truth, boxes = _small_tags(20, 24, n=1)
    one = TagDetector(DICT_4, refine="none", upsample_below=100).detect(img, regions=boxes, tag_sizes=[24])
    assert one.ids.tolist() == [0] and np.abs(one.corners[0] - truth[0]).max() < 1.0


def test_upsampling_setting_is_in_the_fingerprint_and_checked():
    assert TagDetector(DICT_4).settings() != TagDetector(DICT_4, upsample_below=0).settings()
    assert TagDetector(DICT_4).settings()["parameters"]["perspectiveRemovePixelPerCell"] == 8
    with pytest.raises(MarkerlabError, match="upsample_below"):
        TagDetector(DICT_4, upsample_below=-1)
    with pytest.raises(MarkerlabError, match="upsample_below"):
        TagDetector(DICT_4, upsample_below="big")
    img, _, boxes = _small_tags(0, 20, n=2)
    with pytest.raises(MarkerlabError, match="one tag size per region"):
        TagDetector(DICT_4).detect(img, regions=boxes, tag_sizes=[20])


def _small_oblique_tag(width: int, height: int, blur: float):
    """A DICT_4X4_50 tag (id 6) warped onto a `width` x `height` px quadrilateral of a grey
    240 x 200 image (a landmark tag seen edge-on from afar), optionally defocused, then JPEG
    quality 85; the image and the tag's true corners (4, 2), pixels."""
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
    pad, side = 40, 240
    flat = np.full((side + 2 * pad,) * 2, 255, np.uint8)
    flat[pad:pad + side, pad:pad + side] = cv2.aruco.generateImageMarker(dictionary, 6, side, borderBits=1)
    quad = np.array([[100, 100], [100 + width, 96], [101 + width, 96 + height], [101, 100 + height]],
                    np.float32)
    square = np.array([[pad, pad], [pad + side, pad], [pad + side, pad + side], [pad, pad + side]], np.float32)
    H = cv2.getPerspectiveTransform(square, quad)
    warped = cv2.warpPerspective(flat, H, (240, 200), flags=cv2.INTER_AREA)
    inside = cv2.warpPerspective(np.full(flat.shape, 255, np.uint8), H, (240, 200)) > 127
    img = np.where(inside, warped, 110).astype(np.uint8)
    if blur:
        img = cv2.GaussianBlur(img, (0, 0), blur)
    _, jpeg = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 85])
    return cv2.imdecode(jpeg, cv2.IMREAD_GRAYSCALE), quad


def test_upsampled_search_decodes_tags_too_small_at_their_size():
    """search_upsample = 3 (the static trial's) keeps every tag the search at the image's size
    finds and adds tags of 6-9 x 14-20 px that it cannot decode, corners within a pixel."""
    plain = TagDetector("DICT_4X4_50", refine="none")
    upsampled = TagDetector("DICT_4X4_50", refine="none", search_upsample=3)
    found_plain = found_up = 0
    for width, height in [(6, 14), (7, 16), (8, 18), (9, 20)]:
        for blur in (0.0, 0.6):
            img, quad = _small_oblique_tag(width, height, blur)
            ids, _ = plain.detect_raw_full(img)
            up_ids, up_corners = upsampled.detect_raw_full(img)
            assert set(ids) <= set(up_ids)
            found_plain += 6 in ids
            if 6 in up_ids:
                found_up += 1
                assert np.abs(up_corners[list(up_ids).index(6)] - quad).max() <= 1.05  # unrefined polygon
    assert found_up >= found_plain + 2, (found_plain, found_up)
    with pytest.raises(MarkerlabError, match="search_upsample"):
        TagDetector("DICT_4X4_50", search_upsample=0)
