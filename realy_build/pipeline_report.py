"""The static quality report of ``realy-build run``: one self-contained HTML page per benchmark.

``BENCH/report/`` holds ``index.html`` (inline CSS, no scripts, nothing outside the folder),
``summary.json`` (the run's summary as given), ``wrap_error.png`` (the per-subject wrap errors
against the REALY paper's range) and ``thumbs/<id>_<kind>.png`` (each subject's figures, at most
:data:`THUMB_PX` pixels on the longer side). The folder is staged beside its place and swapped in
whole, so a reader never sees half a report.

numpy, matplotlib (imported inside the figure functions, Agg canvases: no pyplot state, safe in a
worker thread) and ``realy_build.core`` only.
"""

from __future__ import annotations

import html
import json
import math
import re
from pathlib import Path
from urllib.parse import quote

import numpy as np

from .core.errors import printable
from .core.fileio import atomic_path, staged_dir, write_text_atomic
from .core.layout import REGIONS
from .core.maskfiles import REGION_COLORS
from .core.png import read_png, write_png

#: The longer side of a thumbnail, in pixels.
THUMB_PX = 256
#: The subject figures shown in the table, in column order: key of ``subject["images"]`` -> heading.
IMAGE_KINDS = {"frontal": "frontal", "heatmap": "wrap heat map", "regions": "regions"}
#: The REALY paper's reported range of wrap errors (mm) and the error above which a subject is flagged.
PAPER_WRAP_ERROR_MM = (0.047, 0.108)
WRAP_ERROR_THRESHOLD_MM = 0.2
#: Grey of the scan outside the regions, light direction and shading of :func:`plot_scan_regions`.
SCAN_GREY = (0.78, 0.78, 0.78)
LIGHT = (0.3, 0.4, 1.0)
AMBIENT, DIFFUSE = 0.35, 0.65
#: The part of the face frame shown (outer eye-corner distances): x from, x to, y from, y to.
FACE_BOX = (-1.2, 1.2, -1.5, 1.1)
STAGES = ("align", "wrap", "masks", "render")
STAGE_COUNTS = ("ran", "skipped", "failed")


# ------------------------------------------------------------------------------------- figures

def _save(fig, png_path) -> Path:
    """Render a matplotlib ``Figure`` on an Agg canvas into ``png_path``, atomically."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    png_path = Path(png_path)
    FigureCanvasAgg(fig)
    with atomic_path(png_path) as tmp:
        fig.savefig(tmp, format="png")
    return png_path


def plot_scan_regions(vertices: np.ndarray, faces: np.ndarray, region_faces: dict[str, np.ndarray],
                      keypoints: np.ndarray, png_path) -> Path:
    """A frontal view of a scan in its face frame, Lambert-shaded grey, with the four REALY regions in
    :data:`REGION_COLORS` (drawn nose, mouth, forehead, cheek: where they overlap the later one shows)
    and a legend. ``region_faces`` maps a region to a bool mask over ``faces``; a region not given is
    left out. Faces outside :data:`FACE_BOX` are not drawn, which keeps a 300k-face scan fast."""
    from matplotlib.figure import Figure
    from matplotlib.patches import Patch

    from .core.face import face_frame
    from .core.figure import draw_faces, face_normals, lambert

    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    vc = face_frame(keypoints).to_canonical(vertices)
    colours = np.tile(np.asarray(SCAN_GREY), (len(faces), 1))
    handles = []
    for name in REGIONS:
        if name not in region_faces:
            continue
        mask = np.asarray(region_faces[name], dtype=bool).ravel()
        if mask.shape != (len(faces),):
            raise ValueError(f"region {name}: the face mask has {mask.size} entries, the scan has {len(faces)} faces")
        colours[mask] = REGION_COLORS[name]
        handles.append(Patch(color=REGION_COLORS[name], label=f"{name} ({int(mask.sum())} faces)"))
    x0, x1, y0, y1 = FACE_BOX
    tri = vc[faces]
    inside = ((tri[:, :, 0].max(1) >= x0) & (tri[:, :, 0].min(1) <= x1)
              & (tri[:, :, 1].max(1) >= y0) & (tri[:, :, 1].min(1) <= y1))
    shown = faces[inside]
    shade = lambert(face_normals(vc, shown), np.asarray(LIGHT), AMBIENT, DIFFUSE)[:, None]
    fig = Figure(figsize=(5, 5.5), dpi=100)
    ax = fig.add_axes([0, 0, 1, 1])
    order = draw_faces(ax, vc, shown, np.clip(colours[inside] * shade, 0, 1), antialiased=False)
    if order.size:
        used = vc[shown[order]].reshape(-1, 3)
        x0, x1 = max(x0, used[:, 0].min()), min(x1, used[:, 0].max())
        y0, y1 = max(y0, used[:, 1].min()), min(y1, used[:, 1].max())
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.axis("off")
    if handles:
        ax.legend(handles=handles, loc="lower left", fontsize=7, framealpha=0.8)
    return _save(fig, png_path)


def wrap_error_histogram(values_mm: list[float], png_path, paper=PAPER_WRAP_ERROR_MM,
                         threshold=WRAP_ERROR_THRESHOLD_MM) -> Path:
    """A histogram of per-subject wrap errors (mm) with the paper's range as a band and the flag
    ``threshold`` as a dashed line; with no (finite) values it says "no built subjects"."""
    from matplotlib.figure import Figure
    from matplotlib.ticker import MaxNLocator

    values = np.asarray([v for v in values_mm if v is not None and math.isfinite(v)], dtype=np.float64)
    fig = Figure(figsize=(6, 3.2), dpi=100)
    ax = fig.add_subplot()
    top = max(threshold * 1.25, paper[1] * 1.25, float(values.max()) * 1.05 if values.size else 0.0)
    ax.axvspan(paper[0], paper[1], color="#7cb8e8", alpha=0.35, label=f"REALY paper: {paper[0]:g}-{paper[1]:g} mm")
    ax.axvline(threshold, color="#c0392b", ls="--", lw=1.2, label=f"flag threshold {threshold:g} mm")
    if values.size:
        ax.hist(values, bins=np.linspace(0, top, 31), color="#34495e", label=f"{values.size} subjects")
    else:
        ax.text(0.5, 0.5, "no built subjects", transform=ax.transAxes, ha="center", va="center", color="#666")
    ax.set_xlim(0, top)
    ax.set_xlabel("per-subject wrap error (mm)")
    ax.set_ylabel("subjects")
    ax.yaxis.set_major_locator(MaxNLocator(integer=True))
    ax.legend(fontsize=8, loc="lower center", bbox_to_anchor=(0.5, 1.0), ncol=3, frameon=False)
    fig.tight_layout()
    return _save(fig, png_path)


# ------------------------------------------------------------------------------------ thumbnails

def _area_weights(n_in: int, n_out: int) -> np.ndarray:
    """(n_out, n_in) weights that average each output pixel's share of the input pixels (area resampling)."""
    edges = np.linspace(0, n_in, n_out + 1)
    lo, hi = edges[:-1, None], edges[1:, None]
    pix = np.arange(n_in)[None]
    w = np.clip(np.minimum(hi, pix + 1) - np.maximum(lo, pix), 0, None)
    return (w / w.sum(axis=1, keepdims=True)).astype(np.float32)


def _thumbnail(image: np.ndarray) -> np.ndarray:
    """``image`` area-resampled to :data:`THUMB_PX` pixels on the longer side (a smaller one is kept),
    as gray, RGB or RGBA (gray+alpha becomes RGBA)."""
    img = image if image.ndim == 3 else image[:, :, None]
    if img.shape[2] == 2:
        img = img[:, :, [0, 0, 0, 1]]
    step = max(1, max(img.shape[:2]) // (4 * THUMB_PX))  # a huge image is thinned first: bounded memory
    img = img[::step, ::step]
    h, w, c = img.shape
    if max(h, w) > THUMB_PX:
        oh, ow = (max(1, round(n * THUMB_PX / max(h, w))) for n in (h, w))
        rows = _area_weights(h, oh) @ img.reshape(h, w * c).astype(np.float32)
        # (oh, c, w) @ (w, ow): a matrix product (BLAS), 50x faster than the same einsum
        out = (rows.reshape(oh, w, c).transpose(0, 2, 1) @ _area_weights(w, ow).T).transpose(0, 2, 1)
        img = np.clip(out.round(), 0, 255).astype(np.uint8)
    return img[:, :, 0] if c == 1 else img


def _safe_name(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]", "_", text) or "_"


def _copy_thumb(source, dest: Path) -> tuple[int, int] | None:
    """Write the thumbnail of PNG ``source`` to ``dest``; its (width, height), or None when
    ``source`` is not given, missing or unreadable."""
    if not source:
        return None
    try:
        thumb = _thumbnail(read_png(source))
    except (OSError, ValueError):
        return None
    write_png(dest, thumb)
    return thumb.shape[1], thumb.shape[0]


# ------------------------------------------------------------------------------------------ page

CSS = """
body{font:14px/1.4 system-ui,sans-serif;margin:24px;color:#222;background:#fafafa}
h1{margin:0 0 4px}h2{margin:28px 0 8px}code{font-size:13px}
table{border-collapse:collapse;background:#fff}th,td{border:1px solid #ddd;padding:4px 8px;vertical-align:top}
th{background:#eef1f4;text-align:left}td.num{text-align:right;white-space:nowrap}
.top{display:flex;gap:32px;flex-wrap:wrap;align-items:flex-start}.top>div{max-width:620px}
.built{color:#1e7d32;font-weight:600}.failed{color:#b71c1c;font-weight:600}.missing{color:#777;font-weight:600}
.flag{background:#ffe08a;border-radius:3px;padding:1px 5px;margin:2px 0;display:inline-block}
.error{color:#b71c1c}.noimg{color:#999;font-style:italic}
td.thumb img{max-width:160px;max-height:180px;display:block}
td.over{background:#ffe08a}.in{color:#1e7d32}.out{color:#b26a00}
"""


def _e(value) -> str:
    return html.escape(printable(value), quote=True)


def _num(value, fmt: str, unit: str = "") -> str:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        return "&ndash;"
    return f"{value:{fmt}}{unit}"


def _id_key(subject: dict):
    sid = str(subject.get("id", ""))
    return (0, int(sid), sid) if sid.isdigit() else (1, 0, sid)


def _wrap_error(subject: dict):
    value = (subject.get("wrap") or {}).get("wrap_error_mm")
    ok = subject.get("status") == "built" and isinstance(value, (int, float)) and math.isfinite(value)
    return float(value) if ok else None


def _stage_table(stages: dict) -> str:
    names = [s for s in STAGES if s in stages] + [s for s in stages if s not in STAGES]
    cols = list(STAGE_COUNTS) + sorted({k for s in names for k in (stages[s] or {})} - set(STAGE_COUNTS))
    rows = "".join(f"<tr><th>{_e(s)}</th>" + "".join(
        f'<td class="num">{_e((stages[s] or {}).get(c, 0))}</td>' for c in cols) + "</tr>" for s in names)
    return f"<table><tr><th>stage</th>{''.join(f'<th>{_e(c)}</th>' for c in cols)}</tr>{rows}</table>"


def _wrap_stats(errors: list[float], paper, threshold: float) -> str:
    band = f"the REALY paper's {paper[0]:g}-{paper[1]:g} mm"
    if not errors:
        return f"<p>No built subject has a wrap error (compare with {band}).</p>"

    def stats(values: list[float]) -> str:
        parts = []
        for label, value in (("mean", float(np.mean(values))), ("median", float(np.median(values)))):
            where = ("in", "within") if paper[0] <= value <= paper[1] else \
                ("out", "below") if value < paper[0] else ("out", "above")
            parts.append(f'{label} <b>{value:.3f} mm</b> <span class="{where[0]}">({where[1]} {band})</span>')
        return "; ".join(parts)

    text = f"<p>Wrap error over {len(errors)} built subjects: {stats(errors)}.</p>"
    kept = [e for e in errors if e <= threshold]
    if kept and len(kept) < len(errors):
        text += (f"<p>Without the {len(errors) - len(kept)} above {threshold:g} mm (the paper filters these): "
                 f"{stats(kept)}.</p>")
    return text


def _subject_row(subject: dict, thumbs: dict[str, tuple[str, tuple[int, int]] | None], threshold: float) -> str:
    status = str(subject.get("status") or "unknown")
    scan = subject.get("scan")
    cells = [f"<td>{_e(subject.get('id', ''))}</td>",
             f'<td title="{_e(scan)}">{_e(Path(scan).name)}</td>' if scan else "<td></td>",
             f'<td class="{_e(status)}">{_e(status)}</td>']
    for kind in IMAGE_KINDS:
        t = thumbs.get(kind)
        if t is None:
            cells.append('<td class="thumb"><span class="noimg">no image</span></td>')
        else:
            src, (w, h) = _e(quote(t[0])), t[1]
            cells.append(f'<td class="thumb"><a href="{src}"><img src="{src}" width="{w}" height="{h}" '
                         f'alt="{_e(kind)} of subject {_e(subject.get("id", ""))}"></a></td>')
    al, wr = subject.get("alignment") or {}, subject.get("wrap") or {}
    cells.append(f'<td class="num">{_num(al.get("median_residual_mm"), ".2f", " mm")}</td>')
    cells.append(f'<td class="num">{_num(al.get("inliers"), ".0f")}/{_num(al.get("landmarks"), ".0f")}</td>')
    detail = (f"median {_num(wr.get('median_mm'), '.3f')} mm, p95 {_num(wr.get('p95_mm'), '.3f')} mm, "
              f"landmarks {_num(wr.get('landmark_error_mm'), '.2f')} mm")
    over = " over" if (_wrap_error(subject) or 0) > threshold else ""
    cells.append(f'<td class="num{over}" title="{detail}">{_num(wr.get("wrap_error_mm"), ".3f", " mm")}</td>')
    notes = [f'<span class="flag">{_e(f)}</span>' for f in subject.get("flags") or []]
    if subject.get("error") or subject.get("failed_stage"):
        stage = f"{_e(subject['failed_stage'])}: " if subject.get("failed_stage") else ""
        notes.append(f'<div class="error">{stage}{_e(subject.get("error") or "")}</div>')
    cells.append(f"<td>{'<br>'.join(notes)}</td>")
    return f"<tr>{''.join(cells)}</tr>"


def _page(summary: dict, subjects: list[dict], thumbs: list[dict], errors: list[float], paper, threshold: float,
          histogram: str) -> str:
    counts = summary.get("counts") or {}
    failed = [str(s.get("id")) for s in subjects if s.get("status") == "failed"]
    missing = [str(s.get("id")) for s in subjects if s.get("status") == "missing"]
    line = f"{counts.get('built', len(subjects) - len(failed) - len(missing))} of " \
           f"{counts.get('subjects', len(subjects))} built"
    line += "".join(f"; {k}: {', '.join(v)}" for k, v in (("failed", failed), ("missing", missing)) if v)
    meta = [("bench", summary.get("bench")), ("template", summary.get("template")),
            ("created", summary.get("created")), ("seconds", summary.get("seconds")),
            ("workers", summary.get("workers")), ("scheduler", summary.get("scheduler"))]
    meta_html = "".join(f"<tr><th>{k}</th><td><code>{_e(v)}</code></td></tr>" for k, v in meta if v is not None)
    heads = ["id", "scan", "status", *IMAGE_KINDS.values(), "alignment residual", "inliers/landmarks",
             "wrap error", "flags and errors"]
    rows = "".join(_subject_row(s, t, threshold) for s, t in zip(subjects, thumbs))
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>REALY benchmark report</title>
<style>{CSS}</style></head><body>
<h1>REALY benchmark report</h1>
<p><b>{_e(line)}</b></p>
<div class="top"><div><table>{meta_html}</table><h2>Stages</h2>{_stage_table(summary.get("stages") or {})}</div>
<div><img src="{histogram}" alt="histogram of the wrap errors" width="600" height="320">
{_wrap_stats(errors, paper, threshold)}</div></div>
<h2>Subjects</h2>
<table><tr>{''.join(f'<th>{_e(h)}</th>' for h in heads)}</tr>{rows}</table>
</body></html>
"""


def write_report(bench: Path, summary: dict) -> Path:
    """Write ``bench/report/`` (``index.html``, ``summary.json``, ``wrap_error.png``, ``thumbs/``) for the
    summary of a ``realy-build run``; an older report is replaced whole. Returns the page's path."""
    bench = Path(bench)
    thresholds = summary.get("thresholds") or {}
    paper = tuple(thresholds.get("paper_wrap_error_mm") or PAPER_WRAP_ERROR_MM)
    threshold = thresholds.get("wrap_error_mm") or WRAP_ERROR_THRESHOLD_MM
    subjects = sorted(summary.get("subjects") or [], key=_id_key)
    errors = [e for e in map(_wrap_error, subjects) if e is not None]
    with staged_dir(bench / "report", tag="partial") as stage:
        write_text_atomic(stage / "summary.json", json.dumps(summary, indent=1, default=str) + "\n")
        wrap_error_histogram(errors, stage / "wrap_error.png", paper=paper, threshold=threshold)
        (stage / "thumbs").mkdir()
        thumbs, used = [], set()
        for s in subjects:
            stem = _safe_name(str(s.get("id", "")))
            while stem in used:
                stem += "_"
            used.add(stem)
            images, row = s.get("images") or {}, {}
            for kind in IMAGE_KINDS:
                rel = f"thumbs/{stem}_{kind}.png"
                size = _copy_thumb(images.get(kind), stage / rel)
                row[kind] = None if size is None else (rel, size)
            thumbs.append(row)
        write_text_atomic(stage / "index.html", _page(summary, subjects, thumbs, errors, paper, threshold,
                                                        "wrap_error.png"))
    return bench / "report" / "index.html"
