"""The README's main job (`realy-build demo`) end to end, on both built-in templates."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from realy_build.data import load_template
from realy_eval.protocol import REGIONS

ANCHORS = Path(__file__).resolve().parents[2] / "shared" / "anchors"


def _check_outputs(out: Path, n: int) -> dict:
    means = {}
    for kind in ("err0.5", "err1.0", "err2.0", "mean"):
        res = json.loads((out / f"eval_{kind}" / "results.json").read_text())
        assert [s["status"] for s in res["subjects"]] == ["ok"] * n
        lines = (out / f"eval_{kind}" / "REALY_error.txt").read_text().splitlines()
        assert len(lines) == n
        for name in ("per_region_errors.png", "error_histogram.png", "summary.txt"):
            assert (out / f"eval_{kind}" / name).stat().st_size > 100
        means[kind] = res["summary"]["regions"]["all"]["mean"]
        for s in res["subjects"]:
            for r in REGIONS:
                assert 0.0 < s["errors_mm"][r] < 10.0
    assert (out / "truth" / "template_masks.png").is_file()
    return means


@pytest.mark.slow
def test_demo_with_the_hifi3d_template(tmp_path, capsys):
    if not (ANCHORS / "realy_data" / "HIFI3D.obj").is_file():
        pytest.skip("reference data ../shared/anchors not present")
    from realy_build.cli import main

    out = tmp_path / "demo"
    assert main(["demo", "--realy-data", str(ANCHORS / "realy_data"), "--out", str(out), "-n", "2",
                 "--density", "1", "--workers", "1", "--quiet", "--no-pipeline"]) == 0
    printed = capsys.readouterr().out
    assert "REALY evaluation (realy protocol): 2 evaluated, 0 failed" in printed
    means = _check_outputs(out, 2)
    assert np.isfinite(list(means.values())).all()


@pytest.mark.slow
def test_demo_with_the_menpo3d_template(tmp_path, monkeypatch, capsys):
    data = ANCHORS / "menpo3d_data"
    if not (data / "template.ply").is_file():
        pytest.skip("reference data ../shared/anchors not present")
    from realy_build.cli import main

    monkeypatch.setenv("REALY_MENPO3D_DATA", str(data))  # the same files the demo fetches from PyPI
    monkeypatch.delenv("REALY_DATA", raising=False)
    out = tmp_path / "demo"
    pytest.importorskip("bpy")
    fast = ["cycles.samples=2", "cycles.denoise=false", "image.width=256", "image.height=256", "camera.fx=625.0",
            "camera.fy=625.0", "camera.cx=128.0", "camera.cy=128.0", "output.crop_size=128"]
    assert main(["demo", "--out", str(out), "-n", "1", "--workers", "1", "--quiet",
                 *sum((["--render-set", x] for x in fast), [])]) == 0
    printed = capsys.readouterr().out
    assert "realy-build run: 2 of 2 built" in printed
    # the side-by-side table ends with the rankings on both benchmarks and a verdict
    assert "== ranking of the methods, best first" in printed and "verdict: the built benchmark ranks" in printed
    assert len(re.findall(r"^ +truth: ", printed, flags=re.M)) == 5  # four regions and "all"
    # the default template's built benchmark measures what the truth measures (BENCHMARKS.md "The
    # demo's table": 0 of 20 on three subjects; 3 of 20, all the mouth, before its fine sampling)
    verdict = re.search(r"^verdict: .*", printed, flags=re.M).group(0)
    assert verdict.endswith("in every region; 0 of 20 means outside max(10 %, 0.05 mm)"), verdict
    bench = out / "benchmark"
    subjects = json.loads((bench / "subjects.json").read_text())["subjects"]
    assert [Path(r["scan"]).name for r in subjects] == ["subject_01.obj", "zz_james.obj"]
    views = json.loads((bench / "REALY_image" / "2" / "views.json").read_text())["views"]
    assert [v["kind"] for v in views] == ["frontal"] + ["random"] * 4
    assert all((bench / "REALY_image" / "2" / v["rgb"]).is_file() for v in views)
    # the real scan aligned from a random pose and scale, then wrapped: the paper's quality range
    align = json.loads((bench / "work" / "2" / "align" / "alignment.json").read_text())
    assert align["converged"] and (bench / "work" / "2" / "align" / "frontal.png").is_file()
    assert align["iterations"][-1]["median_residual_mm"] < 5.0
    # james aligned to the template's file is 1/933 mm per (micrometre) unit; the template, and so the
    # aligned frame, is in REALY's units (realy_build.data.in_realy_space): 1 / (933 x rescaled)
    rescaled = load_template("menpo3d").rescaled
    assert align["template_rescaled"] == rescaled and abs(align["mm_per_unit"] * 933.0 * rescaled - 1) < 0.05
    # the benchmark is in REALY's normalised space (REALY's own subjects: 8.5-9.9 mm per unit), not in
    # micrometres, where REALY's 1-unit constants measured something else (issue 25)
    assert all(7.0 < m < 13.0 for m in np.loadtxt(bench / "metrical_scale.txt")[:2])
    report = json.loads((bench / "work" / "2" / "wrap" / "wrap_report.json").read_text())
    print(f"\njames wrap error {report['wrap_error_mm']:.4f} mm (median {report['median_mm']:.4f})")
    assert report["wrap_error_mm"] < 0.2 and not report["flagged"]
    assert (bench / "work" / "2" / "wrap" / "wrap_heatmap.png").stat().st_size > 10_000
    assert sorted(p.name for p in (bench / "REALY_scan_region" / "2").glob("*.obj")) == \
        ["cheek.obj", "forehead.obj", "mouth.obj", "nose.obj"]
    assert (bench / "report" / "index.html").is_file()
    _check_outputs(out, 1)
    # the same predictions evaluated on the exact truth too
    assert json.loads((out / "eval_truth_mean" / "results.json").read_text())["subjects"][0]["status"] == "ok"
    # the demo's topology files: the template as OBJ with a 68-row barycentric file
    rows = json.loads((out / "topology" / "menpo3d_template.txt").read_text())
    assert len(rows) == 68
