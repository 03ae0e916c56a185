"""The session report: one self-contained HTML page a lab can read offline.

:func:`write_report` gathers what the pipeline wrote in ``output/`` — ``calibration.json``,
each trial's ``summary.json``, the PNG figures and, for a synthetic session run by the demo,
``truth_comparison.json`` — and writes ``output/report.html``: tables of calibration
quality, marker coverage, the labelling of identical spheres (how many samples carry a label,
swaps corrected, what was left unlabelled, how sure the static trial's labels are, labels to
check) and joint-angle ranges, and every figure embedded as a base64 PNG
(``data:`` URIs), with inline CSS and no script, so the page opens from a USB stick or an
e-mail attachment with no network and no other file.

Each trial's cameras carry the flags of :mod:`capture.app.camera_checks` (no or few
detections, few observations, a reprojection RMS far above the calibration's), with the
warning that named them; cameras left out of the session (``exclude_cameras``) are named.

Units in the tables: pixels for reprojection errors, millimetres for residuals and
positions errors, degrees for angles, metres for camera positions.
"""

from __future__ import annotations

import base64
import datetime as _dt
import html
import json
import re
from collections.abc import Iterable, Sequence
from pathlib import Path

from capture.app.text import fmt_number
from capture.trajectories import atomic_write

__all__ = ["LAST_RUN_FILE", "render_report", "write_report"]

#: How the last run of the session ended (written by the pipeline, shown by the report).
LAST_RUN_FILE = "last_run.json"

_CORNER = re.compile(r"_c[0-3]$")

_CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",Roboto,sans-serif;margin:2em auto;max-width:1100px;
color:#222;line-height:1.4;padding:0 1em}
h1{border-bottom:2px solid #345;padding-bottom:.2em}h2{margin-top:2em;color:#345}
table{border-collapse:collapse;margin:.8em 0;font-size:.9em}
th,td{border:1px solid #bbb;padding:.25em .6em;text-align:right}
th{background:#eef2f6}td:first-child,th:first-child{text-align:left}
img{max-width:100%;border:1px solid #ddd;margin:.5em 0}
.warn{color:#a40}.ok{color:#070}.muted{color:#777;font-size:.85em}
details{margin:.5em 0}summary{cursor:pointer;color:#345}
"""


def _read(path: Path) -> dict:
    try:
        return json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}


def _num(v, digits: int = 2, scale: float = 1.0, unit: str = "") -> str:
    """:func:`~capture.app.text.fmt_number` for HTML: escaped, an en dash where not measured."""
    return "&ndash;" if v is None else html.escape(fmt_number(v, digits, scale=scale, unit=unit))


def _table(head: Sequence[str], rows: Iterable[Sequence[str]], *, css: str = "") -> str:
    out = [f'<table class="{css}"><thead><tr>' + "".join(f"<th>{html.escape(h)}</th>" for h in head)
           + "</tr></thead><tbody>"]
    for row in rows:
        out.append("<tr>" + "".join(f"<td>{cell}</td>" for cell in row) + "</tr>")
    out.append("</tbody></table>")
    return "".join(out)


def _image(path: Path, alt: str) -> str:
    if not path.is_file():
        return ""
    data = base64.b64encode(path.read_bytes()).decode("ascii")
    return f'<figure><img alt="{html.escape(alt)}" src="data:image/png;base64,{data}"></figure>'


def _calibration_section(out: Path) -> str:
    cal = _read(out / "calibration.json")
    parts = ["<h2>Calibration</h2>"]
    if not cal:
        parts.append('<p class="muted">No calibration in this output folder.</p>')
        return "".join(parts)
    parts.append(f"<p>Overall RMS reprojection error: <b>{_num(cal.get('rms_px'), 3)} px</b> over "
                 f"{_num(cal.get('frames'), 0)} frames of calibration footage"
                 f" ({_num(cal.get('desynchronised_views'), 0)} desynchronised views left out); "
                 "calibration file <code>calibration.toml</code> (lab metres, Z up).</p>")
    rows = []
    for name, c in cal.get("cameras", {}).items():
        centre = c.get("centre_m") or [None] * 3
        dropped = c.get("degenerate_views") or {}
        rows.append([html.escape(name), _num(c.get("rms_px"), 3), _num(c.get("views"), 0),
                     html.escape(", ".join(f"{n} {why}" for why, n in dropped.items())) or "&ndash;",
                     f"{c.get('size', ['?', '?'])[0]} &times; {c.get('size', ['?', '?'])[1]}",
                     _num(c.get("fx_px"), 1), _num(c.get("fy_px"), 1), _num(c.get("cx_px"), 1),
                     _num(c.get("cy_px"), 1), ", ".join(_num(v, 3) for v in centre)])
    parts.append(_table(["camera", "RMS (px)", "views", "degenerate views left out", "image (px)", "fx (px)",
                         "fy (px)", "cx (px)", "cy (px)", "centre (m)"], rows, css="calibration"))
    excluded = cal.get("excluded_cameras") or []
    if excluded:
        parts.append(f'<p class="warn excluded">Left out of the calibration and of every trial: '
                     f'{", ".join(html.escape(c) for c in excluded)} (exclude_cameras, or --exclude-camera).</p>')
    warns = cal.get("warnings") or []
    if warns:
        parts.append("<ul>" + "".join(f'<li class="warn">{html.escape(w)}</li>' for w in warns) + "</ul>")
    parts.append(_image(out / "camera_layout.png", "camera layout and capture volume"))
    parts.append(_image(out / "calibration_errors.png", "reprojection errors per camera"))
    return "".join(parts)


def _coverage_section(out: Path, trials: Sequence[str]) -> str:
    parts = ["<h2>Marker coverage</h2>"]
    rows, details = [], []
    for trial in trials:
        m = _read(out / trial / "summary.json").get("markers")
        if not m:
            rows.append([html.escape(trial)] + ['<span class="muted">not tracked</span>'] + [""] * 6)
            continue
        mpf = m.get("markers_per_frame", {})
        res = m.get("residual_mm", {})
        flagged = m.get("flagged_cameras") or []
        rows.append([html.escape(trial) + (f' <span class="warn">(flagged: {", ".join(map(html.escape, flagged))})'
                                           "</span>" if flagged else ""),
                     _num(m.get("frames"), 0), _num(m.get("markers"), 0),
                     _num(m.get("measured_fraction"), 1, 100, " %"),
                     f"{_num(mpf.get('min'), 0)} / {_num(mpf.get('median'), 0)} / {_num(mpf.get('max'), 0)}",
                     _num(m.get("gaps"), 0), _num(m.get("filled_samples"), 0),
                     f"{_num(res.get('median'), 2)} / {_num(res.get('p95'), 2)}"])
        per = m.get("per_marker", {})
        prow = [[html.escape(lab), _num(v.get("measured_fraction"), 1, 100, " %"),
                 _num(v.get("final_fraction"), 1, 100, " %"), _num(v.get("gaps"), 0),
                 _num(v.get("longest_gap_frames"), 0), _num(v.get("residual_mm_median"), 2),
                 _num(v.get("mean_cameras"), 1)] for lab, v in per.items() if not _CORNER.search(lab)]
        reproj = m.get("reprojection", {})
        checks = m.get("cameras", {})
        rrow = [[html.escape(cam), _num(checks.get(cam, {}).get("detections"), 0), _num(v.get("observations"), 0),
                 _num(v.get("rms_px"), 3), _num(v.get("median_px"), 3), _num(v.get("noise_px"), 3),
                 _flags(checks.get(cam, {}).get("flags"))] for cam, v in reproj.items()]
        flagged = [c for c in checks.values() if c.get("flags")]
        details.append(
            f"<h3>{html.escape(trial)}</h3>"
            + "".join(f'<p class="warn camera-flag">{html.escape(c.get("message", ""))}</p>' for c in flagged)
            + (f'<p class="warn excluded">Cameras left out: {", ".join(map(html.escape, m["excluded_cameras"]))}.</p>'
               if m.get("excluded_cameras") else "")
            + _image(out / trial / "marker_quality.png", f"{trial} residuals and gaps")
            + (_table(["camera", "detections", "observations", "RMS (px)", "median (px)", "noise (px)",
                       "flags"], rrow, css="reprojection") if rrow else "")
            + _image(out / trial / "reprojection.png", f"{trial} reprojection errors")
            + f"<details><summary>every marker of {html.escape(trial)} (tag centres)</summary>"
            + _table(["marker", "measured", "after filling", "gaps", "longest gap (frames)",
                      "median residual (mm)", "mean cameras"], prow, css="markers")
            + "</details>")
    parts.append(_table(["trial", "frames", "markers", "measured samples", "markers per frame min / median / max",
                         "gaps", "filled samples", "residual median / p95 (mm)"], rows, css="coverage"))
    parts.extend(details)
    return "".join(parts)


def _labelling_section(out: Path, trials: Sequence[str]) -> str:
    """Identical spheres: how well each trial was labelled, and how sure the static labels are."""
    rows, notes = [], []
    for trial in trials:
        lab = _read(out / trial / "summary.json").get("labelling")
        if not lab:
            continue
        suspect = lab.get("suspect") or {}
        rows.append([html.escape(trial), _num(lab.get("labelled_fraction"), 2, 100, " %"),
                     _num(lab.get("n_samples"), 0), _num(lab.get("unlabelled_points"), 0),
                     _num(lab.get("unlabelled_tracks"), 0), _num(lab.get("swaps_corrected"), 0),
                     _num(lab.get("seeds"), 0),
                     (f'<span class="warn">{html.escape(", ".join(suspect))}</span>' if suspect else "none")])
        for label, why in suspect.items():
            notes.append(f'<li class="warn">{html.escape(trial)}: {html.escape(label)} {html.escape(why)}.</li>')
        static = lab.get("static")
        if static:
            cls = "ok" if static.get("sure") else "warn"
            notes.insert(0, f'<li class="{cls} static-labelling">{html.escape(trial)}: '
                            f"{html.escape(static.get('summary', ''))}</li>")
            rms = static.get("landmark_rms_m") or {}
            worst = static.get("worst") or {}
            if rms:
                seg_rows = [[html.escape(seg), _num(v, 1, 1000), html.escape(worst.get(seg, {}).get("label", "")),
                             _num(worst.get(seg, {}).get("distance_m"), 1, 1000)] for seg, v in rms.items()]
                notes.append("<li><details><summary>the static labels against the template, per segment"
                             "</summary>" + _table(["segment", "markers from the template, RMS (mm)",
                                                     "farthest marker", "its distance (mm)"], seg_rows,
                                                    css="static-labelling") + "</details></li>")
    if not rows:
        return ""
    return ("<h2>Labelling (identical spheres)</h2>"
            + _table(["trial", "samples labelled", "samples", "unlabelled samples", "unlabelled trajectories",
                      "swaps corrected", "seeds", "labels to check"], rows, css="labelling")
            + ("<ul>" + "".join(notes) + "</ul>" if notes else ""))


def _flags(flags) -> str:
    """A camera's flags (:mod:`capture.app.camera_checks`) for a table cell."""
    if not flags:
        return '<span class="ok">&ndash;</span>'
    return '<span class="warn">' + html.escape(", ".join(flags)) + "</span>"


def _angles_section(out: Path, trials: Sequence[str]) -> str:
    parts = ["<h2>Joint angles</h2>"]
    any_ = False
    for trial in trials:
        k = _read(out / trial / "summary.json").get("kinematics")
        if not k:
            continue
        any_ = True
        rows = [[html.escape(col), _num(v.get("min"), 1), _num(v.get("max"), 1), _num(v.get("range"), 1),
                 _num(v.get("mean"), 1), _num(v.get("valid_fraction"), 0, 100, " %")]
                for col, v in k.get("angles", {}).items()]
        parts.append(f"<h3>{html.escape(trial)}</h3>"
                     + _table(["angle", "min (deg)", "max (deg)", "range (deg)", "mean (deg)", "frames"], rows,
                              css="angles")
                     + _image(out / trial / "angles.png", f"{trial} joint angles"))
    if not any_:
        parts.append('<p class="muted">No joint kinematics in this output folder.</p>')
    return "".join(parts)


def _truth_section(out: Path) -> str:
    t = _read(out / "truth_comparison.json")
    if not t:
        return ""
    parts = ["<h2>Against the truth (synthetic session)</h2>"]
    rows = [[html.escape(cam), _num(v.get("position_mm"), 2), _num(v.get("rotation_deg"), 3),
             _num(v.get("reprojection_px"), 3)] for cam, v in t.get("calibration", {}).items()]
    if rows:
        parts.append(_table(["camera", "centre error (mm)", "rotation error (deg)", "reprojection (px)"], rows,
                            css="truth-calibration"))
    m = t.get("markers", {})
    if m:
        parts.append(f"<p>Marker RMS error: <b>{_num(m.get('rms_mm'), 3)} mm</b>.</p>")
    lab = t.get("labels", {})
    if lab:
        parts.append(f"<p>Labels: <b>{_num(lab.get('right_percent'), 2)} %</b> of the markers' "
                     f"{_num(lab.get('measured_samples'), 0)} reconstructed samples carry the right label; "
                     f"{_num(lab.get('wrong_samples'), 0)} carry another marker's (the longest for "
                     f"{_num(lab.get('longest_wrong_frames'), 0)} frames).</p>")
    rows = [[html.escape(f"{j} {a}"), _num(v, 3)] for j, angles in t.get("joints", {}).items()
            for a, v in angles.items()]
    if rows:
        parts.append(_table(["joint angle", "RMS error (deg)"], rows, css="truth-joints"))
    return "".join(parts)


def _timing_section(out: Path, trials: Sequence[str]) -> str:
    """The cameras' time offsets (``time_offsets`` of calibration.json and of each trial's
    summary.json), in milliseconds against the first camera, and their warnings."""
    sources = [("calibration", _read(out / "calibration.json").get("time_offsets"))]
    sources += [(t, (_read(out / t / "summary.json").get("markers") or {}).get("time_offsets")) for t in trials]
    rows, warns = [], []
    for where, t in sources:
        if not t or not t.get("cameras"):
            continue
        cells = []
        for k in range(len(t["cameras"])):
            o, se = t["offsets_s"][k], t["stderr_s"][k]
            cells.append("&ndash;" if o is None or not t["estimable"][k] else
                         _num(o, 2, 1e3) + ("" if not se else f" &plusmn; {_num(se, 2, 1e3)}"))
        rows.append([html.escape(where), html.escape(t.get("source", t.get("method", ""))), *cells])
        warns += [f"{where}: {w}" for w in t.get("warnings", []) if where != "calibration"]
    if not rows:
        return ""
    cams = next(t for _, t in sources if t and t.get("cameras"))["cameras"]
    return ("<h2>Camera time offsets</h2><p>Exposure instants of each camera against "
            f"{html.escape(cams[0])}'s (ms); the 2D tracks of a camera out of step are resampled to the "
            "common instants before calibration and triangulation.</p>"
            + _table(["footage", "from", *cams], rows, css="time-offsets")
            + ("<ul>" + "".join(f'<li class="warn">{html.escape(w)}</li>' for w in warns) + "</ul>"
               if warns else ""))


def _last_run_section(out: Path) -> str:
    """A banner when the last run did not finish: what it was doing and why it stopped."""
    run = _read(out / LAST_RUN_FILE)
    status = run.get("status")
    if status in (None, "ok"):
        return ""
    when = (_dt.datetime.fromtimestamp(run["finished"], _dt.UTC).strftime("%Y-%m-%d %H:%M UTC")
            if isinstance(run.get("finished"), int | float) else "at an unknown time")
    what = {"failed": "failed", "interrupted": "was interrupted"}.get(status, html.escape(str(status)))
    step = f" in step <b>{html.escape(str(run['step']))}</b>" if run.get("step") else ""
    error = f": {html.escape(str(run['error']))}" if run.get("error") else "."
    return (f'<p class="warn last-run"><b>The last run ({html.escape(str(run.get("command", "markerlab")))}, '
            f"{when}) {what}</b>{step}{error} What follows is what earlier runs left in the output "
            "folder.</p>")


def render_report(out, *, name: str, trials: Sequence[str], static_trial: str | None = None) -> str:
    """The report page as HTML text (see :func:`write_report`).

    The page names no path of the machine that made it (it is shared with others): the
    output folder is the session's ``output/``.
    """
    out = Path(out)
    when = _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M UTC")
    trial_list = ", ".join(html.escape(t) + (" (static)" if t == static_trial else "") for t in trials)
    body = [f"<h1>markerlab session report: {html.escape(name)}</h1>", _last_run_section(out),
            f'<p class="muted">Generated {when} from the session\'s <code>output/</code> folder. Trials: '
            f"{trial_list}. Lab frame: metres, Z up, origin at the floor board.</p>",
            _calibration_section(out), _timing_section(out, trials), _coverage_section(out, trials),
            _labelling_section(out, trials),
            _angles_section(out, trials),
            _truth_section(out)]
    return ("<!DOCTYPE html><html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>markerlab report: {html.escape(name)}</title><style>{_CSS}</style></head><body>"
            + "".join(body) + "</body></html>\n")


def _without_root(text: str, root: Path) -> str:
    """`text` with the session folder's absolute path taken out of every path under it (as
    written, resolved, and HTML-escaped), so that the page names no folder of this machine."""
    for r in {str(Path(root)), str(Path(root).resolve())}:
        for form in {r, html.escape(r)}:
            text = text.replace(form + "/", "").replace(form, ".")
    return text


def write_report(session) -> Path:
    """Write ``output/report.html`` for a session from what its output folder holds.

    Parameters
    ----------
    session : capture.app.session.Session

    Returns
    -------
    Path
        The report file (written atomically).
    """
    text = _without_root(render_report(session.output, name=session.name, trials=list(session.trials),
                                       static_trial=session.static_trial), session.root)
    path = session.output / "report.html"
    return atomic_write(path, lambda tmp: tmp.write_text(text, encoding="utf-8"))
