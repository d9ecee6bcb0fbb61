"""The static report of ``realy-build run`` (realy_build.pipeline_report): a self-contained page that
escapes what it shows, survives missing images, replaces an older report whole, and loads in a
real browser (Debian's chromium through playwright) without errors or broken images."""

from __future__ import annotations

import html
import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from realy_build.core.layout import REGIONS
from realy_build.core.maskfiles import REGION_COLORS
from realy_build.core.png import read_png, write_png
from realy_build.pipeline_report import THUMB_PX, plot_scan_regions, wrap_error_histogram, write_report

ERROR = 'subject 3: /abs/scans/c<&"d>.obj: the scan mesh is empty'
REQUIRE_BROWSER = os.environ.get("REALY_REQUIRE_BROWSER", "0").strip() not in ("", "0")


def _image(h: int, w: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w, 3), np.uint8)
    img[..., 0] = np.linspace(0, 255, w, dtype=np.uint8)[None]
    img[..., 1] = np.linspace(0, 255, h, dtype=np.uint8)[:, None]
    img[..., 2] = rng.integers(0, 255, (h, w), dtype=np.uint8)
    return img


def _summary(bench: Path) -> dict:
    work = bench / "work"
    for sid in ("1", "10"):
        (work / sid).mkdir(parents=True)
        write_png(work / sid / "frontal.png", _image(600, 550, 1))
        write_png(work / sid / "regions.png", _image(550, 500, 2)[..., :1].squeeze(-1))  # gray
    write_png(work / "1" / "wrap_heatmap.png", np.dstack([_image(300, 700, 3), np.full((300, 700), 200, np.uint8)]))
    (work / "3").mkdir()
    (work / "3" / "frontal.png").write_bytes(b"not a png")
    subject = lambda sid, **kw: {"id": sid, "scan": f"/abs/scans/{sid}.obj", "status": "built", "error": None,
                                 "failed_stage": None, "flags": [], **kw}
    return {
        "bench": str(bench), "template": "hifi3d", "created": "2026-12-15T15:00:00Z",
        "counts": {"subjects": 3, "built": 2, "failed": 1, "missing": 0},
        "stages": {"align": {"ran": 3, "skipped": 0, "failed": 1}, "wrap": {"ran": 2, "skipped": 0, "failed": 0},
                   "masks": {"ran": 2, "skipped": 0, "failed": 0}, "render": {"ran": 2, "skipped": 0, "failed": 0}},
        "seconds": 12.5, "workers": 2, "scheduler": "tcp://127.0.0.1:8786",
        "thresholds": {"wrap_error_mm": 0.2, "paper_wrap_error_mm": [0.047, 0.108], "min_inlier_fraction": 0.5},
        "subjects": [  # deliberately out of order: the page sorts by numeric id
            subject("10", scan='/abs/scans/b<&"x>.obj',
                    alignment={"median_residual_mm": 2.5, "inliers": 20, "landmarks": 68, "iterations": 4,
                               "mm_per_unit": 9.7},
                    wrap={"wrap_error_mm": 0.31, "median_mm": 0.2, "p95_mm": 0.6, "landmark_error_mm": 2.0},
                    flags=["wrap error 0.31 mm > 0.2 mm (the paper filters these)", "few inliers: 20 of 68 landmarks"],
                    images={"frontal": str(work / "10" / "frontal.png"), "regions": str(work / "10" / "regions.png"),
                            "heatmap": str(work / "10" / "wrap_heatmap.png")}),  # no such file
            subject("3", status="failed", error=ERROR, failed_stage="align", alignment=None, wrap=None,
                    images={"frontal": str(work / "3" / "frontal.png"), "heatmap": None}),  # unreadable, None
            subject("1", alignment={"median_residual_mm": 1.2, "inliers": 60, "landmarks": 68, "iterations": 4,
                                    "mm_per_unit": 9.7},
                    wrap={"wrap_error_mm": 0.06, "median_mm": 0.04, "p95_mm": 0.15, "landmark_error_mm": 1.1},
                    images={k: str(work / "1" / f"{k if k != 'heatmap' else 'wrap_heatmap'}.png")
                            for k in ("frontal", "heatmap", "regions")}),
        ],
    }


#: Images the page of :func:`_summary` shows: the histogram, three thumbnails of 1 and two of 10.
EXPECTED_IMAGES = 1 + 3 + 2


@pytest.fixture()
def report(tmp_path):
    bench = tmp_path / "BENCH"
    summary = _summary(bench)
    return bench, summary, write_report(bench, summary)


def test_report_is_self_contained_escaped_and_replaced_whole(report):
    bench, summary, index = report
    assert index == bench / "report" / "index.html" and index.is_file()
    page = index.read_text(encoding="utf-8")
    assert "REALY benchmark report" in page and "2 of 3 built; failed: 3" in page
    for sid in ("1", "3", "10"):
        assert f"<td>{sid}</td>" in page
    assert page.index("<td>1</td>") < page.index("<td>3</td>") < page.index("<td>10</td>")
    assert html.escape(ERROR, quote=True) in page and ERROR not in page
    assert "b&lt;&amp;&quot;x&gt;.obj" in page and 'b<&"x>' not in page
    assert page.count("no image") == 3 * 3 - (EXPECTED_IMAGES - 1)  # 10's heat map, 3's three
    assert "0.047-0.108 mm" in page
    assert "few inliers: 20 of 68 landmarks" in page and 'class="flag"' in page
    assert page.count('class="num over"') == 1  # 10's wrap error, above the 0.2 mm threshold
    thumbs = sorted(p.name for p in (bench / "report" / "thumbs").iterdir())
    assert thumbs == ["10_frontal.png", "10_regions.png", "1_frontal.png", "1_heatmap.png", "1_regions.png"]
    for name in thumbs:
        img = read_png(bench / "report" / "thumbs" / name)
        assert max(img.shape[:2]) == THUMB_PX and min(img.shape[:2]) > 100, (name, img.shape)
        assert f'src="thumbs/{name}"' in page
    assert 'src="/' not in page and "file:" not in page and "<script" not in page
    assert json.loads((bench / "report" / "summary.json").read_text()) == summary
    assert read_png(bench / "report" / "wrap_error.png").shape[:2] == (320, 600)

    (bench / "report" / "stale.txt").write_text("from the older report")
    summary["subjects"] = summary["subjects"][:1]
    write_report(bench, summary)
    assert not (bench / "report" / "stale.txt").exists()
    assert "<td>1</td>" not in (bench / "report" / "index.html").read_text(encoding="utf-8")
    assert sorted(p.name for p in bench.iterdir()) == ["report", "work"]  # no .report.partial-* left
    assert json.loads((bench / "report" / "summary.json").read_text()) == summary


@pytest.mark.parametrize("values", [[], [0.07], [0.05, 0.06, 0.31, float("nan")]])
def test_wrap_error_histogram_takes_any_number_of_values(tmp_path, values):
    png = wrap_error_histogram(values, tmp_path / "h.png")
    assert png == tmp_path / "h.png" and read_png(png).shape[:2] == (320, 600)


def _launch_chromium():
    chromium = shutil.which("chromium")
    problem = None if chromium else "no chromium on PATH"
    try:
        from playwright.sync_api import sync_playwright
    except ImportError as exc:
        problem = problem or f"playwright cannot be imported ({exc})"
    if problem:
        if REQUIRE_BROWSER:
            pytest.fail(f"REALY_REQUIRE_BROWSER=1: {problem}")
        pytest.skip(problem)
    exe = "/usr/bin/chromium" if Path("/usr/bin/chromium").is_file() else chromium
    return sync_playwright, exe


def open_in_browser(index: Path, shot: Path) -> tuple[list, list, list, int]:
    """Load a page in headless chromium: (console errors, failed requests, broken images, image count);
    its full-page screenshot goes to ``shot``."""
    sync_playwright, exe = _launch_chromium()
    errors, failed = [], []
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=exe, args=["--no-sandbox"])
        try:
            page = browser.new_page(viewport={"width": 1400, "height": 900})
            page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
            page.on("requestfailed", lambda r: failed.append(r.url))
            page.goto(index.as_uri(), wait_until="load")
            broken = page.evaluate(
                "Array.from(document.images).filter(i => !i.complete || i.naturalWidth === 0).map(i => i.src)")
            n_images = page.evaluate("document.images.length")
            page.screenshot(path=str(shot), full_page=True)
        finally:
            browser.close()
    return errors, failed, broken, n_images


def test_report_loads_in_chromium_without_errors(report, tmp_path):
    _, _, index = report
    shot = tmp_path / "report.png"
    errors, failed, broken, n_images = open_in_browser(index, shot)
    if os.environ.get("REALY_REPORT_SCREENSHOT"):  # to look at the page: a path to copy the screenshot to
        shutil.copy(shot, os.environ["REALY_REPORT_SCREENSHOT"])
    assert errors == [] and failed == [] and broken == []
    assert n_images == EXPECTED_IMAGES
    assert shot.stat().st_size > 0


def _face_grid(n: int = 80):
    """A bump z = sqrt(2.5 - x^2 - y^2) over a square grid (faces towards +z), and 85 keypoints
    whose eyes, nose tip and mouth give the grid's own axes as the face frame."""
    t = np.linspace(-1, 1, n)
    x, y = np.meshgrid(t, t, indexing="ij")
    z = np.sqrt(2.5 - x**2 - y**2)
    vertices = np.stack([x, y, z], axis=-1).reshape(-1, 3) * 50.0  # "mm"
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([b, d, c], 1)])
    kp = np.zeros((85, 3))
    surface = lambda px, py: (px * 50, py * 50, np.sqrt(2.5 - px**2 - py**2) * 50)
    for i in range(36, 42):
        kp[i] = surface(-0.35, 0.3)
    for i in range(42, 48):
        kp[i] = surface(0.35, 0.3)
    kp[36], kp[45] = surface(-0.5, 0.3), surface(0.5, 0.3)
    kp[48:68] = surface(0.0, -0.45)
    kp[30] = surface(0.0, 0.0)
    return vertices, faces, kp


def test_plot_scan_regions_shows_the_four_regions(tmp_path):
    vertices, faces, kp = _face_grid()
    centre = vertices[faces].mean(axis=1) / 50.0
    cx, cy = centre[:, 0], centre[:, 1]
    regions = {"nose": (np.abs(cx) < 0.15) & (cy > -0.3) & (cy < 0.2),
               "mouth": (np.abs(cx) < 0.35) & (cy < -0.35) & (cy > -0.6),
               "forehead": cy > 0.5,
               "cheek": (np.abs(cx) > 0.4) & (np.abs(cx) < 0.8) & (cy < 0.2) & (cy > -0.5)}
    regions["cheek"] |= regions["nose"] & (cy > 0.1)  # an overlap: drawn later, the cheek wins there
    png = plot_scan_regions(vertices, faces, regions, kp, tmp_path / "regions.png")
    img = read_png(png)[..., :3].astype(np.float64)
    assert img.shape[:2] == (550, 500)
    bright = img.max(axis=2)
    chroma = img / np.maximum(bright, 1)[..., None]
    lit = bright > 40
    for name in REGIONS:
        ref = np.asarray(REGION_COLORS[name]) / max(REGION_COLORS[name])
        hits = lit & (np.abs(chroma - ref).max(axis=2) < 0.04)
        assert hits.sum() > 200, (name, int(hits.sum()))
    grey = lit & (np.abs(chroma - 1).max(axis=2) < 0.02) & (bright < 250)  # the shaded scan outside the regions
    assert grey.sum() > 1000
