"""Bad input to ``realy-eval``: every problem is one line naming the subject and the file, the failed
subject is recorded, the others are still evaluated, and no partial output is left behind.

Per-subject problems (broken predictions, broken ground truth, bad prediction keypoints) are all
put into ONE run, with one good subject (``30``, a copy of synthetic subject 3, evaluated after
most of the failures): evaluating a subject costs ~3 s, a failure almost nothing, so one run keeps
the file fast while each case is still checked by its own test. Ground-truth problems get their
own subject ids (copies of subject 2 with one file broken), so they cannot mask each other.
Problems with the arguments themselves (unknown topology, missing folders) end the run with exit
code 2 and are tested one by one.
"""

from __future__ import annotations

import csv
import io
import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from realy_eval.protocol import REGIONS

GOOD = "30"  # the good subject: a copy of synthetic subject 3 (its ground truth copied to id 30)
N_SCALES = 40  # metrical_scale.txt of the broken benchmark: ids 1..40 have a scale, 50 has none


@dataclass(frozen=True)
class Case:
    stem: str  # prediction file stem = the subject as reported
    file: str  # the file the message must name: "pred:<name>", "kp:<name>", "gtkp:<name>", "gtreg:<rel>"
    words: tuple[str, ...]  # what the message must say about the problem


CASES = [
    # predictions
    Case("abc", "pred:abc.obj", ("numeric subject id",)),
    Case("2_garbage", "pred:2_garbage.obj", ("unparsable vertex coordinate",)),
    Case("2_v2coords", "pred:2_v2coords.obj", ("line 12", "vertex needs 3 coordinates, got 2")),
    Case("2_face_beyond", "pred:2_face_beyond.obj", ("references vertex 20482", "20481 vertices")),
    Case("2_face_cut", "pred:2_face_cut.obj", ("face needs at least 3 corners, got 2",)),
    Case("2_cut", "pred:2_cut.obj", ()),  # cut at 70 % of its bytes, mid-line in the face list
    Case("2_nan", "pred:2_nan.obj", ("NaN or infinite", "vertex 11")),
    Case("2_inf", "pred:2_inf.obj", ("NaN or infinite", "vertex 11")),
    Case("2_repeated", "pred:2_repeated.obj", ("degenerate", "face 1")),
    Case("2_samevertex", "pred:2_samevertex.obj", ("degenerate",)),
    Case("2_flame", "pred:2_flame.obj", ("5023 vertices", "topology HIFI3D", "does not match")),
    Case("2_kp67", "kp:2_kp67.txt", ("wrong keypoint count: 67", "68 or 85")),
    Case("2_nokp", "kp:", ("no keypoint file", "2_nokp.txt")),
    # ground truth (a copy of subject 2 under a new id, one file broken)
    Case("4", "gtkp:4.obj", ("wrong keypoint count: 84", "expected 85")),
    Case("5", "gtreg:5/mouth.obj", ("not found",)),
    Case("6", "gtkp:6.obj", ("ground-truth keypoints not found",)),
    Case("7", "gtreg:7/mouth.obj", ("no faces",)),
    Case("8", "gtreg:8/nose.obj", ("no vertices",)),
    Case("9", "gtreg:9/forehead.obj", ("NaN or infinite",)),
    Case("50", "scale:", ("no metrical scale for subject 50", f"{N_SCALES} lines")),
]


@dataclass
class Broken:
    run: object
    pred: Path
    kp: Path
    gt_kp: Path
    gt_regions: Path
    scale: Path

    def path_of(self, case: Case) -> Path:
        kind, _, rel = case.file.partition(":")
        root = {"pred": self.pred, "kp": self.kp, "gtkp": self.gt_kp, "gtreg": self.gt_regions,
                "scale": self.scale}[kind]
        return root / rel if rel else root


def _lines(path: Path) -> list[str]:
    return path.read_text().splitlines(keepends=True)


def _edit(src: Path, dst: Path, edit) -> None:
    lines = _lines(src)
    edit(lines)
    dst.write_text("".join(lines))


def _vertex_lines(lines):
    return [i for i, ln in enumerate(lines) if ln.startswith("v ")]


def _face_lines(lines):
    return [i for i, ln in enumerate(lines) if ln.startswith("f ")]


def _keypoints_of(synth_bench, obj: Path) -> np.ndarray:
    from realy_build.core.keypoints import read_barycentric
    from realy_build.core.obj import read_obj

    faces = read_obj(synth_bench.realy_data / "HIFI3D.obj").faces
    return read_barycentric(synth_bench.realy_data / "HIFI3D.txt").evaluate(read_obj(obj).vertices, faces)


@pytest.fixture(scope="module")
def broken(synth_bench, realy_eval, tmp_path_factory) -> Broken:
    root = tmp_path_factory.mktemp("broken")
    gt_kp, gt_reg = root / "gt" / "REALY_HIFI3D_keypoints", root / "gt" / "REALY_scan_region"
    shutil.copytree(synth_bench.keypoints, gt_kp)
    shutil.copytree(synth_bench.regions, gt_reg)
    scales = np.loadtxt(synth_bench.scale)
    all_scales = np.full(N_SCALES, 10.0)
    all_scales[: scales.size] = scales
    all_scales[int(GOOD) - 1] = scales[2]
    scale = root / "gt" / "metrical_scale.txt"
    np.savetxt(scale, all_scales)

    pred, kp = root / "pred", root / "kp"
    pred.mkdir()
    kp.mkdir()
    src2 = synth_bench.predictions / "2.obj"
    kp2 = _keypoints_of(synth_bench, src2)

    # the good subject, evaluated after the broken predictions and ground truths 4..9
    shutil.copytree(gt_reg / "3", gt_reg / GOOD)
    shutil.copyfile(gt_kp / "3.obj", gt_kp / f"{GOOD}.obj")
    shutil.copyfile(synth_bench.predictions / "3.obj", pred / f"{GOOD}.obj")
    np.savetxt(kp / f"{GOOD}.txt", _keypoints_of(synth_bench, pred / f"{GOOD}.obj"), fmt="%.17g")

    # --- broken predictions (all against subject 2, whose ground truth is fine)
    shutil.copyfile(src2, pred / "abc.obj")
    np.savetxt(kp / "abc.txt", kp2, fmt="%.17g")

    def set_vertex(k, text):  # k: 0-based vertex
        return lambda lines: lines.__setitem__(_vertex_lines(lines)[k], text + "\n")

    _edit(src2, pred / "2_garbage.obj", set_vertex(10, "v 0.1 g@rbage 0.3"))
    _edit(src2, pred / "2_v2coords.obj", set_vertex(10, "v 0.1 0.2"))  # file line 12 (after mtllib)
    _edit(src2, pred / "2_nan.obj", set_vertex(10, "v nan 0.2 0.3"))
    _edit(src2, pred / "2_inf.obj", set_vertex(10, "v 0.1 inf 0.3"))

    def last_face(text):
        return lambda lines: lines.__setitem__(_face_lines(lines)[-1], text + "\n")

    n_vertices = len(_vertex_lines(_lines(src2)))
    assert n_vertices == 20481
    _edit(src2, pred / "2_face_beyond.obj", last_face(f"f 1 2 {n_vertices + 1}"))
    _edit(src2, pred / "2_face_cut.obj", last_face("f 1 2"))
    data = src2.read_bytes()
    cut = int(len(data) * 0.7)
    assert data[:cut].rfind(b"\nf ") > data[:cut].rfind(b"\nv ")  # mid-way through the face list
    assert data[cut - 1:cut] != b"\n"  # mid-line
    (pred / "2_cut.obj").write_bytes(data[:cut])

    def repeat_corner(lines):
        i = _face_lines(lines)[0]
        corners = lines[i].split()[1:]
        lines[i] = f"f {corners[0]} {corners[0]} {corners[2]}\n"

    _edit(src2, pred / "2_repeated.obj", repeat_corner)

    def same_vertex(lines):  # the second corner of face 1 moved onto its first corner
        a, b = (int(c.split("/")[0]) - 1 for c in lines[_face_lines(lines)[0]].split()[1:3])
        vl = _vertex_lines(lines)
        lines[vl[b]] = lines[vl[a]]

    _edit(src2, pred / "2_samevertex.obj", same_vertex)
    shutil.copyfile(synth_bench.realy_data / "FLAME.obj", pred / "2_flame.obj")
    shutil.copyfile(src2, pred / "2_kp67.obj")
    np.savetxt(kp / "2_kp67.txt", kp2[:67], fmt="%.17g")
    shutil.copyfile(src2, pred / "2_nokp.obj")  # no 2_nokp.txt

    # --- broken ground truth: subject 2's files under ids 4..9 and 50, one file broken each
    for sid in ("4", "5", "6", "7", "8", "9", "50"):
        shutil.copytree(gt_reg / "2", gt_reg / sid)
        shutil.copyfile(gt_kp / "2.obj", gt_kp / f"{sid}.obj")
        shutil.copyfile(src2, pred / f"{sid}.obj")
        np.savetxt(kp / f"{sid}.txt", kp2, fmt="%.17g")
    _edit(gt_kp / "2.obj", gt_kp / "4.obj", lambda lines: lines.pop(_vertex_lines(lines)[-1]))
    (gt_reg / "5" / "mouth.obj").unlink()
    (gt_kp / "6.obj").unlink()
    _edit(gt_reg / "2" / "mouth.obj", gt_reg / "7" / "mouth.obj",
          lambda lines: [lines.pop(i) for i in reversed(_face_lines(lines))])
    (gt_reg / "8" / "nose.obj").write_text("")
    _edit(gt_reg / "2" / "forehead.obj", gt_reg / "9" / "forehead.obj",
          lambda lines: lines.__setitem__(_vertex_lines(lines)[3], "v 0.1 nan 0.3\n"))

    run = realy_eval([*synth_bench.gt_args(keypoints=gt_kp, regions=gt_reg, scale=scale), "--prediction", str(pred),
                      "--prediction_keypoints", str(kp), *synth_bench.hifi3d_args(), "--no_plots"], root / "out")
    return Broken(run, pred, kp, gt_kp, gt_reg, scale)


# ------------------------------------------------------------------------------ the whole run


def test_broken_run_layout(broken):
    run = broken.run
    assert run.code == 1, run.err
    stems = [s["subject"] for s in run.results["subjects"]]
    assert sorted(stems) == sorted([c.stem for c in CASES] + [GOOD])
    summary = json.loads((run.save / "summary.json").read_text())
    assert summary["n_evaluated"] == 1 and summary["n_failed"] == len(CASES)


def test_good_subject_still_evaluated(broken):
    run = broken.run
    good = run.subjects[GOOD]
    assert good["status"] == "ok", good["message"]
    assert all(np.isfinite(good["errors_mm"][r]) and good["errors_mm"][r] > 0 for r in REGIONS)
    # evaluated after failures (files are taken in subject-id order)
    order = [s["subject"] for s in run.results["subjects"]]
    assert order.index(GOOD) > order.index("9")
    lines = (run.save / "REALY_error.txt").read_text().splitlines()
    assert [ln.split("\t")[0] for ln in lines] == [GOOD]
    assert float(lines[0].split("\t")[2]) == pytest.approx(good["errors_mm"]["nose"], abs=1e-6)
    assert sorted(p.name for p in (run.save / "error_maps").iterdir()) == [GOOD]
    assert sorted(p.name for p in (run.save / "error_maps" / GOOD).iterdir()) == sorted(f"{r}.ply" for r in REGIONS)
    # the summary covers only the evaluated subject
    assert run.results["summary"]["regions"]["nose"]["mean"] == pytest.approx(good["errors_mm"]["nose"], rel=1e-12)


def test_no_partial_files(broken):
    save = broken.run.save
    assert not [p for p in save.rglob("*") if p.name.endswith(".part")]
    assert not [p for p in save.rglob(".*")]  # no temporary files of any name


def test_summary_txt_lists_failures(broken):
    txt = (broken.run.save / "summary.txt").read_text()
    assert "1 evaluated, " + f"{len(CASES)} failed" in txt.splitlines()[0]
    assert f"failed ({len(CASES)}):" in txt
    assert txt == broken.run.out + f"failed ({len(CASES)}):\n" + "".join(
        f"  {s['message']}\n" for s in broken.run.results["subjects"] if s["status"] != "ok")


def test_results_csv_failed_rows(broken):
    rows = list(csv.DictReader(io.StringIO((broken.run.save / "results.csv").read_text())))
    failed = {r["subject"]: r for r in rows if r["status"] == "failed"}
    assert set(failed) == {c.stem for c in CASES}
    subjects = broken.run.subjects
    for stem, row in failed.items():
        assert row["message"] == subjects[stem]["message"] and row["error_mm"] == ""
    assert [r["region"] for r in rows if r["subject"] == GOOD] == [*REGIONS, "all"]


# ------------------------------------------------------------------------------- case by case


@pytest.mark.parametrize("case", CASES, ids=[c.stem for c in CASES])
def test_failed_subject(broken, case):
    run = broken.run
    rec = run.subjects[case.stem]
    msg = rec["message"]
    assert rec["status"] == "failed"
    assert "errors_mm" not in rec and "all_mm" not in rec
    assert msg and "\n" not in msg and "\r" not in msg, repr(msg)
    assert msg.startswith(f"subject {case.stem}: "), msg
    assert rec["subject_id"] == (None if case.stem == "abc" else int(case.stem.split("_")[0]))
    if not case.file.startswith("scale:"):  # the scale case: see test_scale_failure_names_the_scale_file
        assert str(broken.path_of(case)) in msg, msg
    for word in case.words:
        assert word in msg, (word, msg)
    # not an unexpected exception turned into a failure: a proper input error
    assert "evaluation failed" not in msg, msg
    # reported: summary.txt, stderr, and nothing written for it
    assert f"  {msg}\n" in (run.save / "summary.txt").read_text()
    assert f"realy-eval: failed: {msg}\n" in run.err
    assert not (run.save / "error_maps" / case.stem).exists()
    assert case.stem not in [ln.split("\t")[0] for ln in (run.save / "REALY_error.txt").read_text().splitlines()]


def test_scale_failure_names_the_scale_file(broken):
    msg = broken.run.subjects["50"]["message"]
    assert broken.scale.name in msg, msg


# ------------------------------------------------------------------ problems with the arguments


def _one_line_error(capsys) -> str:
    cap = capsys.readouterr()
    lines = cap.err.strip().splitlines()
    assert len(lines) == 1, cap.err
    assert lines[0].startswith("realy-eval: error: "), lines[0]
    assert cap.out == ""
    return lines[0]


def _run(argv):
    from realy_eval.cli import main

    return main([*argv, "--quiet"])


def test_unknown_topology_name(synth_bench, tmp_path, capsys):
    save = tmp_path / "out"
    code = _run([*synth_bench.gt_args(), "--prediction", str(synth_bench.predictions),
                 "--template_topology", "NOPE3D", "--template_dir", str(synth_bench.realy_data), "--save", str(save)])
    assert code == 2
    line = _one_line_error(capsys)
    assert "unknown topology 'NOPE3D'" in line and "NOPE3D.obj" in line and str(synth_bench.realy_data) in line, line
    assert not save.exists()  # nothing evaluated, nothing written


def test_topology_name_without_default_data_folder(synth_bench, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)  # no ./data here
    code = _run([*synth_bench.gt_args(), "--prediction", str(synth_bench.predictions), "--save", "out"])
    assert code == 2
    line = _one_line_error(capsys)
    assert "unknown topology 'HIFI3D'" in line and "data" in line, line


def test_topology_obj_path_missing_or_without_txt(synth_bench, tmp_path, capsys):
    missing = tmp_path / "missing" / "X.obj"
    assert _run([*synth_bench.gt_args(), "--prediction", str(synth_bench.predictions),
                 "--template_topology", str(missing), "--save", str(tmp_path / "out")]) == 2
    assert str(missing.parent) in _one_line_error(capsys)
    lonely = tmp_path / "LONELY.obj"
    shutil.copyfile(synth_bench.realy_data / "HIFI3D.obj", lonely)
    assert _run([*synth_bench.gt_args(), "--prediction", str(synth_bench.predictions),
                 "--template_topology", str(lonely), "--save", str(tmp_path / "out")]) == 2
    line = _one_line_error(capsys)
    assert "LONELY.txt" in line and "LONELY" in line, line


def test_topology_keypoints_not_matching_its_mesh(synth_bench, tmp_path, capsys):
    """A topology whose keypoint file is another topology's (HIFI3D.txt beside FLAME's mesh)."""
    shutil.copyfile(synth_bench.realy_data / "FLAME.obj", tmp_path / "MIX.obj")
    shutil.copyfile(synth_bench.realy_data / "HIFI3D.txt", tmp_path / "MIX.txt")
    assert _run([*synth_bench.gt_args(), "--prediction", str(synth_bench.predictions),
                 "--template_topology", "MIX", "--template_dir", str(tmp_path), "--save", str(tmp_path / "out")]) == 2
    line = _one_line_error(capsys)
    assert "MIX.txt" in line and "does not match" in line, line


def test_topology_with_84_keypoints(synth_bench, tmp_path, capsys):
    shutil.copyfile(synth_bench.realy_data / "HIFI3D.obj", tmp_path / "H84.obj")
    rows = json.loads((synth_bench.realy_data / "HIFI3D.txt").read_text())
    (tmp_path / "H84.txt").write_text(json.dumps(rows[:84]))
    assert _run([*synth_bench.gt_args(), "--prediction", str(synth_bench.predictions),
                 "--template_topology", "H84", "--template_dir", str(tmp_path), "--save", str(tmp_path / "out")]) == 2
    line = _one_line_error(capsys)
    assert "H84.txt" in line and "wrong keypoint count: 84" in line, line


def test_missing_prediction_folder(synth_bench, tmp_path, capsys):
    missing = tmp_path / "no_such_folder"
    save = tmp_path / "out"
    assert _run([*synth_bench.args(missing), "--save", str(save)]) == 2
    line = _one_line_error(capsys)
    assert str(missing) in line and "prediction folder not found" in line, line
    assert not save.exists()


def test_empty_prediction_folder(synth_bench, tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "notes.txt").write_text("no meshes here")
    assert _run([*synth_bench.args(empty), "--save", str(tmp_path / "out")]) == 2
    line = _one_line_error(capsys)
    assert str(empty) in line and "no .obj" in line, line


def test_missing_scale_file(synth_bench, tmp_path, capsys):
    missing = tmp_path / "metrical_scale.txt"
    assert _run([*synth_bench.args(scale=missing), "--save", str(tmp_path / "out")]) == 2
    line = _one_line_error(capsys)
    assert str(missing) in line and "not found" in line, line


@pytest.mark.parametrize("argv", [["--save", "out"], ["--prediction", "p", "--save", "out", "--workers", "0"],
                                  ["--prediction", "p", "--save", "out", "--protocol", "nope"]],
                         ids=["no --prediction", "workers 0", "unknown protocol"])
def test_unusable_arguments_exit_2(argv, capsys):
    from realy_eval.cli import main

    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    assert "realy-eval: error:" in capsys.readouterr().err


# ------------------------------------------------------------- template mask and scale file problems


@pytest.mark.parametrize("content", [None, "1,0,x\n"], ids=["missing", "unparsable"])
def test_bad_template_mask_is_a_one_line_error(synth_bench, tmp_path, capsys, content):
    mask = tmp_path / "mask.txt"
    if content is not None:
        mask.write_text(content)
    assert _run([*synth_bench.args(), "--template_mask", str(mask), "--save", str(tmp_path / "out")]) == 2
    assert str(mask) in _one_line_error(capsys)


def test_non_finite_or_negative_scale_is_rejected(synth_bench, realy_eval, tmp_path):
    scale = tmp_path / "metrical_scale.txt"
    scale.write_text("nan\n-3.0\n10.0\n")
    pred = tmp_path / "pred"
    pred.mkdir()
    for sid in ("1", "2"):
        shutil.copyfile(synth_bench.predictions / f"{sid}.obj", pred / f"{sid}.obj")
    run = realy_eval([*synth_bench.args(pred, scale=scale), "--workers", "2", "--no_plots", "--no_error_maps"],
                     tmp_path / "out")
    if run.code == 2:  # rejected up front: a one-line error naming the file
        assert str(scale) in run.err and len(run.err.strip().splitlines()) == 1
        return
    assert run.code == 1
    for sid in ("1", "2"):
        rec = run.subjects[sid]
        assert rec["status"] == "failed" and scale.name in rec["message"], rec
