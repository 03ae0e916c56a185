"""The session report: self-contained HTML with the tables and embedded figures, readable offline."""

import base64
import json
import re
from html.parser import HTMLParser
from types import SimpleNamespace

import numpy as np
import pytest

from capture.app.plots import plot_joint_angles, plot_marker_quality, plot_reprojection_errors
from capture.app.report import render_report, write_report
from capture.trajectories import MarkerTrajectories
from tests.capture.app.browser import rendered_dom


class _Page(HTMLParser):
    """Tables (as lists of rows of cell text) and image sources of a page."""

    def __init__(self):
        super().__init__()
        self.tables, self.all_tables, self.images, self.links = {}, {}, [], []
        self._table = self._row = self._cell = None

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "table":
            self._table = []  # tables of one class: the last one, and all in `all_tables`
            self.tables[a.get("class", "")] = self._table
            self.all_tables.setdefault(a.get("class", ""), []).append(self._table)
        elif tag == "tr" and self._table is not None:
            self._row = []
            self._table.append(self._row)
        elif tag in ("td", "th") and self._row is not None:
            self._cell = []
        elif tag == "img":
            self.images.append(a.get("src", ""))
        elif tag in ("link", "script"):
            self.links.append(tag)

    def handle_endtag(self, tag):
        if tag in ("td", "th") and self._cell is not None:
            self._row.append("".join(self._cell).strip())
            self._cell = None
        elif tag == "table":
            self._table = None

    def handle_data(self, data):
        if self._cell is not None:
            self._cell.append(data)


def _page(text):
    p = _Page()
    p.feed(text)
    return p


@pytest.fixture(scope="module")
def output(tmp_path_factory):
    """An output folder as the pipeline leaves it: calibration.json, a tracked and a processed trial."""
    out = tmp_path_factory.mktemp("session") / "output"
    (out / "walk").mkdir(parents=True)
    (out / "static").mkdir()
    (out / "calibration.json").write_text(json.dumps({
        "rms_px": 0.214, "warnings": ["camera 'c1': few views near the image corners"],
        "cameras": {name: {"rms_px": 0.2 + 0.01 * k, "views": 40 + k, "fx_px": 900.0, "fy_px": 901.0,
                           "cx_px": 640.0, "cy_px": 360.0, "size": [1280, 720], "centre_m": [1.0, 2.0, 2.5]}
                    for k, name in enumerate(["c0", "c1"])}}))
    rng = np.random.default_rng(0)
    n = 60
    pos = rng.normal(size=(n, 3, 3))
    pos[10:14, 1] = np.nan
    traj = MarkerTrajectories(["RASI", "RASI_c0", "LASI"], 50.0, pos, residuals=np.abs(rng.normal(1e-3, 3e-4, (n, 3))),
                              filled=np.zeros((n, 3), bool))
    plot_marker_quality(traj, out / "walk" / "marker_quality.png", title="walk")
    plot_reprojection_errors({"c0": rng.rayleigh(0.2, 100), "c1": rng.rayleigh(0.3, 100)}, out / "walk" / "reprojection.png")
    t = np.arange(n) / 50.0
    angles = {"knee_r_flexion": 30 * np.sin(t), "knee_r_adduction": np.cos(t), "knee_r_internal_rotation": t}
    plot_joint_angles(t, angles, out / "walk" / "angles.png", joints={"knee_r": list(angles)},
                      truth={k: v + 0.1 for k, v in angles.items()})
    markers = {"frames": n, "markers": 3, "measured_fraction": 0.977, "gaps": 1, "filled_samples": 0,
               "markers_per_frame": {"min": 2, "median": 3, "max": 3},
               "residual_mm": {"median": 1.01, "p95": 1.52},
               "per_marker": {"RASI": {"measured_fraction": 1.0, "final_fraction": 1.0, "gaps": 0},
                              "RASI_c0": {"measured_fraction": 0.93, "gaps": 1},
                              "LASI": {"measured_fraction": 1.0, "gaps": 0}},
               "reprojection": {"c0": {"rms_px": 0.25, "median_px": 0.2, "noise_px": 0.31,
                                       "observations": 180}}}
    kin = {"angles": {k: {"min": float(v.min()), "max": float(v.max()), "range": float(np.ptp(v)),
                          "mean": float(v.mean()), "valid_fraction": 1.0} for k, v in angles.items()}}
    (out / "walk" / "summary.json").write_text(json.dumps({"trial": "walk", "markers": markers, "kinematics": kin}))
    (out / "static" / "summary.json").write_text(json.dumps({"trial": "static", "markers": markers}))
    (out / "truth_comparison.json").write_text(json.dumps({
        "calibration": {"c0": {"position_mm": 0.5, "rotation_deg": 0.01, "reprojection_px": 0.2}},
        "markers": {"rms_mm": 0.4}, "joints": {"knee_r": {"flexion": 0.3}}}))
    return out, angles


def test_report_has_the_tables_with_the_numbers(output):
    out, angles = output
    page = _page(render_report(out, name="lab day", trials=["static", "walk", "run"], static_trial="static"))
    cal = page.tables["calibration"]
    assert cal[0][:3] == ["camera", "RMS (px)", "views"]
    assert cal[1][:3] == ["c0", "0.200", "40"] and cal[2][:3] == ["c1", "0.210", "41"]
    cov = page.tables["coverage"]
    assert [r[0] for r in cov[1:]] == ["static", "walk", "run"]
    assert cov[2][1:4] == ["60", "3", "97.7 %"] and cov[2][-1] == "1.01 / 1.52"
    assert "not tracked" in cov[3][1]
    rows = {r[0]: r for r in page.tables["angles"][1:]}
    assert rows["knee_r_flexion"][3] == f"{np.ptp(angles['knee_r_flexion']):.1f}"
    # tag corners are left out of the per-marker table (they follow their tag)
    static, walk = page.all_tables["markers"]
    assert [r[0] for r in walk[1:]] == [r[0] for r in static[1:]] == ["RASI", "LASI"]
    assert page.tables["truth-joints"][1] == ["knee_r flexion", "0.300"]
    # each camera's pixel noise, estimated from the trial
    assert page.tables["reprojection"][0] == ["camera", "detections", "observations", "RMS (px)",
                                              "median (px)", "noise (px)", "flags"]
    assert page.tables["reprojection"][1] == ["c0", "–", "180", "0.250", "0.200", "0.310", "–"]


def test_report_is_self_contained(output):
    out, _ = output
    text = render_report(out, name="x", trials=["walk"])
    page = _page(text)
    assert len(page.images) == 3  # quality, reprojection, angles; the layout is absent here
    for src in page.images:
        assert src.startswith("data:image/png;base64,")
        assert base64.b64decode(src.split(",", 1)[1])[:8] == b"\x89PNG\r\n\x1a\n"
    assert not page.links  # no stylesheet or script to fetch
    assert not re.search(r"""(src|href)=["']?(https?:|//)""", text)


def test_report_of_an_empty_output_folder(tmp_path):
    page = _page(render_report(tmp_path, name="new", trials=["walk"]))
    assert page.tables["coverage"][1][0] == "walk"
    assert "calibration" not in page.tables


def test_report_renders_in_a_browser(output, tmp_path):
    out, _ = output
    session = SimpleNamespace(output=out, root=out.parent, name="lab <day> & night", trials={"static": {}, "walk": {}},
                              static_trial="static")
    path = write_report(session)
    shot = tmp_path / "shot.png"
    dom = rendered_dom(path, screenshot=shot)
    page = _page(dom)
    assert "lab &lt;day&gt; &amp; night" in dom  # escaped, not markup
    assert {"calibration", "coverage", "angles", "markers"} <= set(page.tables)
    assert page.tables["coverage"][2][0] == "walk"
    import cv2

    img = cv2.imread(str(shot))
    assert img is not None and img.shape[0] > 100
    assert (img < 200).any(axis=2).mean() > 0.02  # text, tables and figures were drawn


def test_report_flags_cameras_and_names_the_excluded(tmp_path):
    """The per-camera checks of a trial (capture.app.camera_checks) and the cameras left out."""
    from capture.app.camera_checks import check_cameras

    out = tmp_path / "output"
    (out / "walk").mkdir(parents=True)
    (out / "calibration.json").write_text(json.dumps({"rms_px": 0.2, "excluded_cameras": ["c3"], "cameras": {}}))
    detected = np.ones((3, 10, 5), bool)
    detected[2] = False
    err = np.where(detected, 0.1, np.nan)
    checks = check_cameras(["c0", "c1", "c2"], detected, err, trial="walk")
    markers = {"frames": 10, "markers": 5, "measured_fraction": 1.0, "gaps": 0, "filled_samples": 0,
               "markers_per_frame": {}, "residual_mm": {}, "per_marker": {},
               "reprojection": {c: {"rms_px": 0.1 if c != "c2" else None, "observations": 50 if c != "c2" else 0}
                                for c in ("c0", "c1", "c2")},
               "cameras": {c.camera: c.as_json() for c in checks}, "flagged_cameras": ["c2"],
               "excluded_cameras": ["c3"]}
    (out / "walk" / "summary.json").write_text(json.dumps({"trial": "walk", "markers": markers}))
    text = render_report(out, name="lab", trials=["walk"])
    page = _page(text)
    assert page.tables["coverage"][1][0] == "walk (flagged: c2)"
    assert page.tables["reprojection"][1:] == [["c0", "50", "50", "0.100", "–", "–", "–"],
                                               ["c1", "50", "50", "0.100", "–", "–", "–"],
                                               ["c2", "0", "0", "–", "–", "–", "no detections"]]
    assert "trial &#x27;walk&#x27;: camera &#x27;c2&#x27;: detected no marker in 10 frames" in text
    assert "Left out of the calibration and of every trial: c3" in text


def test_time_offsets_table_and_warnings(tmp_path):
    """The cameras' offsets (ms, with their standard errors) from calibration.json and from a
    trial that timed the cameras by its markers, and that trial's warnings by camera name."""
    from calibration.synchronisation import TimeOffsets

    out = tmp_path / "output"
    (out / "walk").mkdir(parents=True)
    board = TimeOffsets(("a", "b", "c"), [0.0, 0.008, np.nan], [0.0, 2e-5, np.nan], [True, True, False],
                        "board", 50.0)
    markers = TimeOffsets(("a", "b", "c"), [0.0, 0.0081, -0.0120], [0.0, 1e-4, 2e-4], [True] * 3,
                          "markers", 50.0)
    (out / "calibration.json").write_text(json.dumps({"time_offsets": board.as_dict(), "warnings": []}))
    (out / "walk" / "summary.json").write_text(json.dumps({"markers": {"time_offsets": {
        **markers.as_dict(), "source": "markers of walk", "warnings": markers.warnings()}}}))
    page = _Page()
    page.feed(render_report(out, name="s", trials=["walk"]))
    rows = page.tables["time-offsets"]
    assert rows[0] == ["footage", "from", "a", "b", "c"]
    assert rows[1][2:] == ["0.00", "8.00 ± 0.02", "–"]
    assert rows[2][:2] == ["walk", "markers of walk"] and rows[2][4] == "-12.00 ± 0.20"
    html_text = render_report(out, name="s", trials=["walk"])
    assert "walk: camera &#x27;c&#x27; is out of step: its frames are exposed -12.00 +/- 0.20 ms" in html_text
