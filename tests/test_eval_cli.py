"""The ``realy-eval`` command line, run in-process on a small synthetic benchmark (3 subjects, density 1).

Every run is checked with values: the files in --save against each other and against a recomputation
from results.json, and the variants (workers, working directory, topology forms, prediction
keypoints, 68-keypoint topologies, protocols) against the baseline run.

Two runs of the same input agree to RUN_RTOL: the NICP solver's decisions depend on the numbers only.
"""

from __future__ import annotations

import csv
import io
import json
import math
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from realy_eval.protocol import REGIONS

#: agreement expected between two runs on the same input (see the module docstring)
RUN_RTOL = 1e-9  # the evaluation is deterministic: no decision depends on timings
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
FAST = ["--no_plots", "--no_error_maps"]


def errors_of(run, subject: str) -> dict[str, float]:
    rec = run.subjects[subject]
    assert rec["status"] == "ok", rec["message"]
    return rec["errors_mm"]


def assert_same_errors(a: dict[str, float], b: dict[str, float], rtol: float = RUN_RTOL) -> None:
    assert set(a) == set(b) == set(REGIONS)
    for r in REGIONS:
        assert a[r] == pytest.approx(b[r], rel=rtol), (r, a[r], b[r])


def copy_predictions(src: Path, dst: Path, mapping: dict[str, str]) -> Path:
    """Copy ``src/<from>.obj`` to ``dst/<to>.obj`` for each ``to: from``."""
    dst.mkdir(parents=True, exist_ok=True)
    for to, frm in mapping.items():
        shutil.copyfile(src / f"{frm}.obj", dst / f"{to}.obj")
    return dst


# ------------------------------------------------------------------------------- baseline run


@pytest.fixture(scope="module")
def baseline(synth_bench, realy_eval, tmp_path_factory):
    """A normal run: 3 subjects, one worker, plots and error maps."""
    save = tmp_path_factory.mktemp("baseline") / "out"
    return realy_eval([*synth_bench.args(), "--workers", "1"], save)


def test_normal_run_exit_code_and_files(baseline):
    assert baseline.code == 0, baseline.err
    for name in ("REALY_error.txt", "results.json", "results.csv", "summary.txt", "summary.json",
                 "per_region_errors.png", "error_histogram.png"):
        assert (baseline.save / name).is_file(), name
    assert not list(baseline.save.rglob("*.part"))
    assert "failed" not in baseline.err


def test_realy_error_txt_official_format(baseline):
    text = (baseline.save / "REALY_error.txt").read_text()
    lines = text.splitlines()
    assert len(lines) == 3 and text.endswith("\n")
    subjects = baseline.subjects
    for line, sid in zip(lines, ("1", "2", "3")):
        fields = line.split("\t")
        # subject, an empty field (two tabs), then nose mouth forehead cheek
        assert fields[0] == sid and fields[1] == "", repr(line)
        assert len(fields) == 6, repr(line)
        values = [float(v) for v in fields[2:]]
        assert all(math.isfinite(v) and v > 0 for v in values)
        for region, field, value in zip(REGIONS, fields[2:], values):
            exact = subjects[sid]["errors_mm"][region]
            assert field == str(float(exact))[:9]  # REALY cuts the printed value to 9 characters
            assert value == pytest.approx(exact, abs=1e-6 * max(1.0, exact))


def test_results_json(baseline):
    res = baseline.results
    assert res["protocol"] == "realy"
    assert res["topology"] == "HIFI3D"
    assert [s["subject"] for s in res["subjects"]] == ["1", "2", "3"]
    for s in res["subjects"]:
        assert s["status"] == "ok" and s["message"] == ""
        assert s["subject_id"] == int(s["subject"])
        errs = s["errors_mm"]
        assert list(errs) == list(REGIONS)
        assert all(math.isfinite(v) and 0 < v < 10 for v in errs.values()), errs  # ~1.5 mm synthetic error
        assert s["all_mm"] == pytest.approx(np.mean([errs[r] for r in REGIONS]), rel=1e-12)
        assert set(s["regions"]) == set(REGIONS)
        for region, d in s["regions"].items():
            for key in ("gicp_h2p_mm", "gicp_p2h_mm", "ricp_h2p_mm", "ricp_p2h_mm"):
                assert math.isfinite(d[key]) and d[key] > 0, (region, key, d[key])
            # rICP refines gICP: the scan->prediction distance does not grow
            assert d["ricp_h2p_mm"] <= d["gicp_h2p_mm"] * 1.001, (region, d)
            assert isinstance(d["ricp_iterations"], int) and d["ricp_iterations"] >= 1
            assert isinstance(d["nicp_steps"], int) and d["nicp_steps"] >= 1
            assert d["n_scan_vertices"] > 100


def test_results_csv(baseline):
    rows = list(csv.DictReader(io.StringIO((baseline.save / "results.csv").read_text())))
    subjects = baseline.subjects
    assert len(rows) == 3 * (len(REGIONS) + 1)
    by_key = {(r["subject"], r["region"]): r for r in rows}
    assert len(by_key) == len(rows)
    for sid, rec in subjects.items():
        for region in REGIONS:
            row = by_key[(sid, region)]
            assert row["status"] == "ok" and row["subject_id"] == sid
            assert float(row["error_mm"]) == pytest.approx(rec["errors_mm"][region], abs=1e-6)
            for key in ("gicp_h2p_mm", "gicp_p2h_mm", "ricp_h2p_mm", "ricp_p2h_mm"):
                assert float(row[key]) == pytest.approx(rec["regions"][region][key], abs=1e-6)
            assert int(row["ricp_iterations"]) == rec["regions"][region]["ricp_iterations"]
            assert int(row["nicp_steps"]) == rec["regions"][region]["nicp_steps"]
        assert float(by_key[(sid, "all")]["error_mm"]) == pytest.approx(rec["all_mm"], abs=1e-6)


def _expected_summary(subjects: list[dict]) -> dict:
    out = {}
    for region in REGIONS:
        v = np.array([s["errors_mm"][region] for s in subjects])
        out[region] = {"mean": v.mean(), "median": np.median(v), "std": v.std(ddof=1)}
    per_subject = np.array([s["all_mm"] for s in subjects])
    out["all"] = {"mean": np.mean([out[r]["mean"] for r in REGIONS]), "median": np.median(per_subject),
                  "std": per_subject.std(ddof=1)}
    return out


def test_summary_json_and_txt_recomputed(baseline):
    res = baseline.results
    expected = _expected_summary(res["subjects"])
    summary = json.loads((baseline.save / "summary.json").read_text())
    assert summary == res["summary"]
    assert summary["n_evaluated"] == 3 and summary["n_failed"] == 0
    for col, stats in expected.items():
        for stat, value in stats.items():
            assert summary["regions"][col][stat] == pytest.approx(value, rel=1e-12), (col, stat)
    # the std is the sample std (ddof=1), not the population one
    nose = np.array([s["errors_mm"]["nose"] for s in res["subjects"]])
    assert summary["regions"]["nose"]["std"] != pytest.approx(nose.std(ddof=0), rel=1e-6)

    txt = (baseline.save / "summary.txt").read_text()
    lines = txt.splitlines()
    assert "3 evaluated, 0 failed" in lines[0] and "realy" in lines[0]
    assert lines[1].split() == [*REGIONS, "all"]
    for line, stat in zip(lines[2:5], ("mean", "median", "std")):
        toks = line.split()
        assert toks[0] == stat
        values = [float(t) for t in toks[1:]]
        for col, value in zip([*REGIONS, "all"], values):
            assert value == pytest.approx(expected[col][stat], abs=6e-4), (stat, col)
    assert "failed (" not in txt


def test_printed_table(baseline):
    summary = baseline.results["summary"]["regions"]
    lines = baseline.out.splitlines()
    header = next(ln for ln in lines if ln.split() == [*REGIONS, "all"])
    assert header
    mean_line = next(ln for ln in lines if ln.split()[:1] == ["mean"])
    assert mean_line.split()[1:] == [f"{summary[c]['mean']:.3f}" for c in [*REGIONS, "all"]]
    for col in [*REGIONS, "all"]:
        assert f"{summary[col]['mean']:.3f}" in baseline.out
    assert "3 evaluated, 0 failed" in baseline.out
    assert baseline.out == (baseline.save / "summary.txt").read_text()  # no failures: the same text


def test_plots_are_valid_png(baseline):
    from PIL import Image

    for name in ("per_region_errors.png", "error_histogram.png"):
        path = baseline.save / name
        assert path.read_bytes()[:8] == PNG_SIGNATURE
        with Image.open(path) as im:
            im.verify()
        with Image.open(path) as im:
            assert im.format == "PNG"
            w, h = im.size
            assert w > 100 and h > 100
            im.load()


def test_error_maps(baseline):
    from realy_build.core.obj import read_obj
    from realy_build.core.ply import read_ply_vertices

    bench_regions = Path(baseline.results["ground_truth"]["regions"])
    for sid, rec in baseline.subjects.items():
        for region in REGIONS:
            path = baseline.save / "error_maps" / sid / f"{region}.ply"
            assert path.is_file(), path
            verts, props = read_ply_vertices(path)
            assert {"error_mm", "red", "green", "blue"} <= set(props)
            err = props["error_mm"].astype(np.float64)
            assert verts.shape == (rec["regions"][region]["n_scan_vertices"], 3)
            assert err.shape == (verts.shape[0],)
            assert np.isfinite(err).all() and (err >= 0).all()
            # float32 in the file: the mean matches the region error to float32 precision
            assert err.mean() == pytest.approx(rec["errors_mm"][region], rel=1e-5)
            # the vertices are the scan region's (merged duplicates aside, same bounding box)
            scan = read_obj(bench_regions / sid / f"{region}.obj")
            assert np.allclose(verts.min(0), scan.vertices.min(0), atol=1e-4)
            assert np.allclose(verts.max(0), scan.vertices.max(0), atol=1e-4)
    assert sorted(p.name for p in (baseline.save / "error_maps").iterdir()) == ["1", "2", "3"]


# ------------------------------------------------------------------------------- variants


def test_workers_2_same_numbers(synth_bench, realy_eval, baseline, tmp_path):
    preds = copy_predictions(synth_bench.predictions, tmp_path / "pred", {"1": "1", "2": "2"})
    run = realy_eval([*synth_bench.args(preds), "--workers", "2", *FAST], tmp_path / "out")
    assert run.code == 0, run.err
    assert [s["subject"] for s in run.results["subjects"]] == ["1", "2"]  # file order, not completion order
    for sid in ("1", "2"):
        assert_same_errors(errors_of(run, sid), errors_of(baseline, sid))
        for region in REGIONS:
            a, b = run.subjects[sid]["regions"][region], baseline.subjects[sid]["regions"][region]
            for key in ("gicp_h2p_mm", "gicp_p2h_mm", "ricp_h2p_mm", "ricp_p2h_mm"):
                assert a[key] == pytest.approx(b[key], rel=RUN_RTOL), (sid, region, key)
    assert len((run.save / "REALY_error.txt").read_text().splitlines()) == 2
    assert not (run.save / "error_maps").exists() and not list(run.save.glob("*.png"))


@pytest.fixture(scope="module")
def elsewhere(synth_bench, realy_eval, tmp_path_factory):
    """Run from an unrelated cwd, topology as a path to its OBJ, predictions 1_a (=1.obj) and 1_b (=2.obj)."""
    cwd = tmp_path_factory.mktemp("elsewhere")
    preds = copy_predictions(synth_bench.predictions, cwd / "pred", {"1_a": "1", "1_b": "2"})
    mp = pytest.MonkeyPatch()
    mp.chdir(cwd)
    try:
        run = realy_eval([*synth_bench.gt_args(), "--prediction", "pred", "--template_topology",
                          str(synth_bench.realy_data / "HIFI3D.obj"), "--workers", "2", *FAST], Path("out"))
    finally:
        mp.undo()
    run.save = cwd / "out"
    return run, preds


def test_other_cwd_topology_path(elsewhere, baseline):
    run, _ = elsewhere
    assert run.code == 0, run.err
    assert (run.save / "REALY_error.txt").is_file()  # --save relative to the cwd
    assert run.results["topology"].endswith("HIFI3D.obj")
    assert_same_errors(errors_of(run, "1_a"), errors_of(baseline, "1"))


def test_suffixed_prediction_names(elsewhere, baseline):
    run, _ = elsewhere
    assert run.code == 0, run.err
    subjects = run.subjects
    assert list(subjects) == ["1_a", "1_b"]
    assert all(s["subject_id"] == 1 and s["status"] == "ok" for s in subjects.values())
    lines = (run.save / "REALY_error.txt").read_text().splitlines()
    assert [ln.split("\t")[0] for ln in lines] == ["1_a", "1_b"]
    # 1_b is subject 2's prediction measured against subject 1: a real, larger error
    b = errors_of(run, "1_b")
    assert all(math.isfinite(v) and v > 0 for v in b.values())
    assert subjects["1_b"]["all_mm"] > subjects["1_a"]["all_mm"]
    assert subjects["1_b"]["all_mm"] != pytest.approx(baseline.subjects["2"]["all_mm"], rel=1e-3)


def test_default_data_folder_in_cwd(synth_bench, realy_eval, baseline, tmp_path, monkeypatch):
    """``realy-eval --prediction P --save S`` as a drop-in for REALY's main.py: everything under ./data."""
    data = tmp_path / "data"
    data.mkdir()
    for name in ("HIFI3D.obj", "HIFI3D.txt"):
        shutil.copyfile(synth_bench.realy_data / name, data / name)
    shutil.copyfile(synth_bench.scale, data / "metrical_scale.txt")
    (data / "REALY_HIFI3D_keypoints").symlink_to(synth_bench.keypoints, target_is_directory=True)
    (data / "REALY_scan_region").symlink_to(synth_bench.regions, target_is_directory=True)
    copy_predictions(synth_bench.predictions, tmp_path / "pred", {"1": "1"})
    monkeypatch.chdir(tmp_path)
    run = realy_eval(["--prediction", "pred", "--template_topology", "HIFI3D", *FAST], Path("out"))
    assert run.code == 0, run.err
    assert run.results["topology"] == "HIFI3D"
    assert run.results["ground_truth"]["regions"] == "./data/REALY_scan_region"
    assert_same_errors(errors_of(run, "1"), errors_of(baseline, "1"))


def _write_prediction_keypoints(bench, pred_obj: Path, out_dir: Path, stems_counts: dict[str, int]) -> np.ndarray:
    from realy_build.core.keypoints import read_barycentric
    from realy_build.core.obj import read_obj

    template = read_obj(bench.realy_data / "HIFI3D.obj")
    pred = read_obj(pred_obj)
    kp = read_barycentric(bench.realy_data / "HIFI3D.txt").evaluate(pred.vertices, template.faces)
    assert kp.shape == (85, 3)
    out_dir.mkdir(parents=True, exist_ok=True)
    for stem, n in stems_counts.items():
        np.savetxt(out_dir / f"{stem}.txt", kp[:n], fmt="%.17g")
    return kp


def test_prediction_keypoints_85_and_68(synth_bench, realy_eval, baseline, tmp_path):
    preds = copy_predictions(synth_bench.predictions, tmp_path / "pred", {"1_k85": "1", "1_k68": "1"})
    kdir = tmp_path / "kp"
    _write_prediction_keypoints(synth_bench, synth_bench.predictions / "1.obj", kdir, {"1_k85": 85, "1_k68": 68})
    assert len(np.loadtxt(kdir / "1_k68.txt")) == 68
    run = realy_eval([*synth_bench.args(preds), "--prediction_keypoints", str(kdir), "--workers", "2", *FAST],
                     tmp_path / "out")
    assert run.code == 0, run.err
    # 85 points equal to the topology's own keypoints: the same result as without the option
    assert_same_errors(errors_of(run, "1_k85"), errors_of(baseline, "1"))
    # 68 points: valid, and the extra points (nose alae, cheeks) are simply not used
    e68 = errors_of(run, "1_k68")
    assert all(math.isfinite(v) and v > 0 for v in e68.values()), e68
    base = errors_of(baseline, "1")
    for r in REGIONS:
        assert e68[r] == pytest.approx(base[r], rel=0.2), (r, e68[r], base[r])
    # the mouth and forehead keypoint sets lie within 0..67: those regions are unchanged
    for r in ("mouth", "forehead"):
        assert e68[r] == pytest.approx(base[r], rel=1e-3)


def test_68_keypoint_topology(synth_bench, realy_eval, baseline, tmp_path):
    tdir = tmp_path / "topo"
    tdir.mkdir()
    shutil.copyfile(synth_bench.realy_data / "HIFI3D.obj", tdir / "HIFI3D68.obj")
    rows = json.loads((synth_bench.realy_data / "HIFI3D.txt").read_text())
    assert len(rows) == 85
    (tdir / "HIFI3D68.txt").write_text(json.dumps(rows[:68]))
    preds = copy_predictions(synth_bench.predictions, tmp_path / "pred", {"1": "1"})
    run = realy_eval([*synth_bench.gt_args(), "--prediction", str(preds), "--template_topology", "HIFI3D68",
                      "--template_dir", str(tdir), *FAST], tmp_path / "out")
    assert run.code == 0, run.err
    assert run.results["topology"] == "HIFI3D68"
    e68, base = errors_of(run, "1"), errors_of(baseline, "1")
    assert all(math.isfinite(v) and v > 0 for v in e68.values()), e68
    for r in REGIONS:
        assert e68[r] == pytest.approx(base[r], rel=0.2), (r, e68[r], base[r])
    assert run.subjects["1"]["all_mm"] == pytest.approx(baseline.subjects["1"]["all_mm"], rel=0.2)


def test_paper_protocol(synth_bench, realy_eval, baseline, tmp_path):
    preds = copy_predictions(synth_bench.predictions, tmp_path / "pred", {"1": "1"})
    run = realy_eval([*synth_bench.args(preds), "--protocol", "paper", *FAST], tmp_path / "out")
    assert run.code == 0, run.err
    assert run.results["protocol"] == "paper"
    assert "paper protocol" in run.out and "paper protocol" in (run.save / "summary.txt").read_text()
    paper, realy = errors_of(run, "1"), errors_of(baseline, "1")
    assert all(math.isfinite(v) and 0 < v < 10 for v in paper.values()), paper
    assert any(paper[r] != pytest.approx(realy[r], rel=1e-4) for r in REGIONS), (paper, realy)
    # a different protocol, not a different benchmark: the same order of magnitude
    assert run.subjects["1"]["all_mm"] == pytest.approx(baseline.subjects["1"]["all_mm"], rel=0.5)


def test_help_mentions_every_output(capsys):
    from realy_eval.cli import main

    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    # the epilog abbreviates pairs as "results.json/.csv": expand them
    expanded = re.sub(r"(\w+)\.(\w+)/\.(\w+)", r"\1.\2 \1.\3", text)
    for name in ("REALY_error.txt", "results.json", "results.csv", "summary.txt", "summary.json",
                 "error_maps/<subject>/<region>.ply", "per_region_errors.png", "error_histogram.png",
                 "region_align_save"):
        assert name in expanded, name
    for flag in ("--prediction", "--save", "--template_topology", "--template_dir", "--prediction_keypoints",
                 "--workers", "--protocol", "--no_plots", "--no_error_maps"):
        assert flag in text
    assert "exit code" in text


def test_region_workers_give_the_same_numbers_bit_for_bit(synth_bench, realy_eval, baseline, tmp_path):
    """--region_workers (the four regions of a subject in up to 4 processes) changes no number: the
    baseline ran with this machine's default; 1 and 3 region processes give exactly its results."""
    preds = copy_predictions(synth_bench.predictions, tmp_path / "pred", {"1": "1", "3": "3"})
    for n in ("1", "3"):
        run = realy_eval([*synth_bench.args(preds), "--region_workers", n, *FAST], tmp_path / f"out{n}")
        assert run.code == 0, run.err
        for sid in ("1", "3"):
            assert_same_errors(errors_of(run, sid), errors_of(baseline, sid), rtol=0.0)
            for region in REGIONS:
                a, b = run.subjects[sid]["regions"][region], baseline.subjects[sid]["regions"][region]
                assert a == b, (n, sid, region)


def test_region_workers_out_of_range_is_a_usage_error(synth_bench, tmp_path, capsys):
    from realy_eval.cli import main

    for bad in ("0", "5", "two"):
        with pytest.raises(SystemExit) as exc:  # argparse's own exit, as for every flag
            main([*synth_bench.args(), "--region_workers", bad, "--save", str(tmp_path / f"out{bad}"), *FAST])
        err = capsys.readouterr().err
        assert exc.value.code == 2 and "--region_workers" in err and "Traceback" not in err, err
        assert not (tmp_path / f"out{bad}").exists()


#: realy-eval whose forked region processes wait, before their first region, while the file
#: argv[1] exists (after touching ``entered-<pid>`` beside it): the test kills one that is certainly
#: holding work of subject 1, however loaded the machine (a kill timed by polling could land after
#: both subjects were done: it did once, under twice the machine's load, exit 0)
HELD_REGIONS = """
import os, sys, time
from pathlib import Path
import realy_eval.pipeline as pipeline
from realy_eval.cli import main
hold, parent, evaluate = Path(sys.argv[1]), os.getpid(), pipeline._evaluate_region
def held(*args, **kwargs):
    if os.getpid() != parent and hold.exists():
        (hold.parent / f"entered-{os.getpid()}").touch()
        while hold.exists():
            time.sleep(0.01)
    return evaluate(*args, **kwargs)
pipeline._evaluate_region = held
sys.exit(main(sys.argv[2:]))
"""


@pytest.mark.slow
def test_a_killed_region_process_fails_its_subject_and_the_next_gets_new_ones(synth_bench, tmp_path):
    """SIGKILL to a region process while it holds work of subject 1: subject 1 fails with one line
    naming it and what happened, subject 2 is evaluated with new region processes, exit code 1."""
    import os
    import signal
    import subprocess
    import sys
    import time

    preds = copy_predictions(synth_bench.predictions, tmp_path / "pred", {"1": "1", "2": "2"})
    save = tmp_path / "out"
    hold = tmp_path / "held" / "hold"
    hold.parent.mkdir()
    hold.touch()
    proc = subprocess.Popen([sys.executable, "-c", HELD_REGIONS, str(hold), *synth_bench.args(preds), "--save",
                             str(save), "--region_workers", "2", "--quiet", *FAST], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    entered = []
    while not entered and proc.poll() is None and time.monotonic() < deadline:
        entered = sorted(hold.parent.glob("entered-*"))
        time.sleep(0.01)
    assert entered, "no region process took work of subject 1"
    os.kill(int(entered[0].name.split("-")[1]), signal.SIGKILL)
    hold.unlink()  # the next subject's processes work
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 1, err
    failed = [line for line in err.splitlines() if line.startswith("realy-eval: failed:")]
    assert failed == [f"realy-eval: failed: subject 1: {preds / '1.obj'}: a region process stopped (killed, out of "
                      "memory or crashed); run with --region_workers 1 to see why"], err
    assert "Traceback" not in err
    results = json.loads((save / "results.json").read_text())
    status = {s["subject"]: s["status"] for s in results["subjects"]}
    assert status == {"1": "failed", "2": "ok"}


def test_default_region_workers_follow_the_cores_per_subject_worker():
    from realy_eval.cli import default_region_workers

    assert default_region_workers(1, cores=2) == 3  # one more than the cores: the regions differ in cost
    assert default_region_workers(2, cores=2) == 1  # one core per subject worker: regions one after another
    assert default_region_workers(1, cores=1) == 1
    assert default_region_workers(1, cores=16) == 4  # four regions at most
    assert default_region_workers(4, cores=8) == 3
    assert default_region_workers(3, cores=8) == 3
