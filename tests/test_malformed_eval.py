"""A corpus of malformed input to ``realy-eval`` and ``realy-eval basis``, each case checked for its
exit code, its one-line message (naming the file or subject and the problem), its inputs left
byte-identical (sha256 of every file, and every link, FIFO and folder, before and after), and no
partial output (no ``.partial-``/``.part-`` leftovers; no output folder when refused up front).

Three groups:

* ``BATCH``: per-subject problems, all in ONE ``realy-eval --workers 2`` run with two good subjects
  (a subject costs ~3 s, a failure almost nothing): file names (``².obj``, control characters,
  undecodable bytes), files that are folders, FIFOs or broken links, ground truth and prediction
  keypoints of every such kind, and a line-indexed metrical scale file with a BOM, CRLF, a blank
  line and broken lines before the good subject's line (which must still give it its own scale).
* ``EVAL_REFUSED``: unusable arguments of ``realy-eval``, refused before any work with exit code 2.
* ``BASIS_REFUSED``: the same for ``realy-eval basis``, plus its numbers; and a few basis runs that
  succeed with a warning (more components asked than the meshes can give, measures on 2 meshes).
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import os
import shutil
import stat
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from realy_eval.protocol import REGIONS
from realy_eval.report import printable

# ------------------------------------------------------------------------------------------ helpers


def tree_state(root: Path) -> dict[str, tuple]:
    """Every entry under ``root``: files by sha256, links by target, FIFOs and folders by kind.
    Nothing but regular files is opened (a FIFO would block)."""
    state: dict[str, tuple] = {}
    if not os.path.lexists(root):
        return state
    for dirpath, dirnames, filenames in os.walk(root, followlinks=False):
        for name in dirnames + filenames:
            path = Path(dirpath) / name
            rel = os.path.relpath(path, root)
            st = os.lstat(path)
            if stat.S_ISLNK(st.st_mode):
                state[rel] = ("link", os.readlink(path))
            elif stat.S_ISDIR(st.st_mode):
                state[rel] = ("dir",)
            elif stat.S_ISREG(st.st_mode):
                state[rel] = ("file", hashlib.sha256(path.read_bytes()).hexdigest())
            else:
                state[rel] = ("special", stat.S_IFMT(st.st_mode))
    return state


def leftovers(*roots: Path) -> list[str]:
    """Staging folders and temporary files (``.NAME.partial-PID``, ``.NAME.part-PID.x``) under ``roots``."""
    found = []
    for root in roots:
        for dirpath, dirnames, filenames in os.walk(root, followlinks=False):
            found += [os.path.join(dirpath, n) for n in dirnames + filenames if ".partial-" in n or ".part-" in n]
    return found


def one_error_line(err: str, prog: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith(f"{prog}: error: "), lines[0]
    assert "Traceback" not in err
    return lines[0]


def call(argv: list[str], capsys) -> tuple[int, str, str]:
    """``realy-eval ARGV`` in-process: exit code (argparse's SystemExit included), stdout, stderr."""
    from realy_eval.cli import main

    capsys.readouterr()
    try:
        code = main(argv)
    except SystemExit as exc:
        code = exc.code
    cap = capsys.readouterr()
    return code, cap.out, cap.err


def fifo(path: Path) -> Path:
    os.mkfifo(path)
    return path


def keypoints_of(bench, obj: Path) -> np.ndarray:
    from realy_build.core.keypoints import read_barycentric
    from realy_build.core.obj import read_obj

    faces = read_obj(bench.realy_data / "HIFI3D.obj").faces
    return read_barycentric(bench.realy_data / "HIFI3D.txt").evaluate(read_obj(obj).vertices, faces)


# ======================================================================= realy-eval: one batch run

N_SCALES = 40
GOOD = {"1_side": 1, "30": 3}  # good predictions: stem -> the synthetic subject they copy


@dataclass(frozen=True)
class Case:
    stem: str  # the prediction's file stem (the subject as given)
    file: str  # the file the message names: "pred", "kp:<name>", "gtkp:<name>", "gtreg:<rel>", "scale"
    words: tuple[str, ...]  # what the message says about the problem
    subject_id: int | None = None


_UNDECODABLE = os.fsdecode(b"2_bad\xff")
BATCH = [
    # file names
    Case("\u00b2", "pred", ("numeric subject id",)),  # '²'.isdigit() is True, int('²') fails
    Case("\u0663", "pred", ("numeric subject id",)),  # Arabic-Indic three: not an ASCII id
    Case("+2", "pred", ("numeric subject id",)),
    Case("2_a\nb", "pred", ("unprintable character U+000A", "rename"), 2),
    Case("2_tab\there", "pred", ("unprintable character U+0009",), 2),
    Case("2_esc\x1b[31m", "pred", ("unprintable character U+001B",), 2),
    Case("2_del\x7f", "pred", ("unprintable character U+007F",), 2),
    Case("2_sep\u2028x", "pred", ("unprintable character U+2028",), 2),
    Case(_UNDECODABLE, "pred", ("not UTF-8", "0xff"), 2),
    # prediction files that are not regular files, or not OBJ
    Case("2_dir", "pred", ("prediction is a folder, not a file",), 2),
    Case("2_fifo", "pred", ("named pipe",), 2),
    Case("2_broken", "pred", ("broken symbolic link",), 2),
    Case("2_loop", "pred", ("symbolic link loop",), 2),
    Case("2_empty", "pred", (), 2),
    Case("2_binary", "pred", (), 2),
    # subject ids without a scale line
    Case("0", "scale", ("no metrical scale for subject 0",), 0),
    Case("99999999999999999999", "scale", ("no metrical scale for subject 99999999999999999999",),
         99999999999999999999),
    Case("50", "scale", ("no metrical scale for subject 50", f"{N_SCALES} lines"), 50),
    # the scale file's own lines (the file is line-indexed: these fail, nothing shifts)
    Case("12", "scale", ("line 12", "blank"), 12),
    Case("13", "scale", ("line 13", "not a number"), 13),
    Case("14", "scale", ("line 14", "2 values"), 14),
    Case("15", "scale", ("line 15", "positive"), 15),
    Case("16", "scale", ("line 16", "nan"), 16),
    Case("17", "scale", ("line 17", "inf"), 17),
    Case("18", "scale", ("line 18", "positive"), 18),
    # ground truth (a copy of subject 2 under a new id, one file broken)
    Case("4", "gtkp:4.obj", ("ground-truth keypoints is a folder",), 4),
    Case("5", "gtreg:5/nose.obj", ("scan region nose", "named pipe"), 5),
    Case("6", "gtreg:6/nose.obj", ("scan region nose not found",), 6),
    Case("7", "gtkp:7.obj", (), 7),  # binary garbage
    Case("8", "gtkp:8.obj", ("broken symbolic link",), 8),
    Case("9", "gtreg:9/cheek.obj", ("scan region cheek is a folder",), 9),
    # prediction keypoints
    Case("2_kpfifo", "kp:2_kpfifo.txt", ("prediction keypoint file", "named pipe"), 2),
    Case("2_kpdir", "kp:2_kpdir.txt", ("prediction keypoint file is a folder",), 2),
    Case("2_kpnan", "kp:2_kpnan.txt", ("NaN",), 2),
    Case("2_kppickle", "kp:2_kppickle.npy", (), 2),
    Case("2_kpcols", "kp:2_kpcols.txt", (), 2),
    Case("2_kpnone", "kp:", ("no keypoint file", "2_kpnone.txt"), 2),
]


@dataclass
class Batch:
    run: object
    root: Path
    pred: Path
    kp: Path
    gt_kp: Path
    gt_regions: Path
    scale: Path
    scales: np.ndarray
    before: dict = field(default_factory=dict)

    def path_of(self, case: Case) -> Path:
        kind, _, rel = case.file.partition(":")
        if kind == "pred":
            return self.pred / f"{case.stem}.obj"
        base = {"kp": self.kp, "gtkp": self.gt_kp, "gtreg": self.gt_regions, "scale": self.scale}[kind]
        return base / rel if rel else base


@pytest.fixture(scope="module")
def batch(synth_bench, realy_eval, tmp_path_factory) -> Batch:
    root = tmp_path_factory.mktemp("malformed_batch")
    inputs = root / "in"
    gt_kp, gt_reg = inputs / "gt" / "REALY_HIFI3D_keypoints", inputs / "gt" / "REALY_scan_region"
    shutil.copytree(synth_bench.keypoints, gt_kp)
    shutil.copytree(synth_bench.regions, gt_reg)
    pred, kp = inputs / "pred", inputs / "kp"
    pred.mkdir()
    kp.mkdir()
    src2 = synth_bench.predictions / "2.obj"
    kp2 = keypoints_of(synth_bench, src2)

    # the metrical scale file: BOM, CRLF, line k for subject k; broken lines 12..18 before line 30
    real = [float(v) for v in (synth_bench.scale).read_text().split()]
    lines = ["10.0"] * N_SCALES
    lines[0], lines[1], lines[29], lines[30] = repr(real[0]), repr(real[1]), repr(real[2]), "10.0"
    lines[11:18] = ["", "abc", "1.0 2.0", "-3", "nan", "inf", "0"]
    scale = inputs / "gt" / "metrical_scale.txt"
    scale.write_bytes(("\ufeff" + "\r\n".join(lines) + "\r\n").encode("utf-8"))

    # good subjects
    for stem, sid in GOOD.items():
        shutil.copyfile(synth_bench.predictions / f"{sid}.obj", pred / f"{stem}.obj")
        np.savetxt(kp / f"{stem}.txt", keypoints_of(synth_bench, pred / f"{stem}.obj"), fmt="%.17g")
    shutil.copytree(gt_reg / "3", gt_reg / "30")
    shutil.copyfile(gt_kp / "3.obj", gt_kp / "30.obj")
    # a hidden prediction: skipped, with a warning
    shutil.copyfile(src2, pred / ".2.obj")

    for case in BATCH:
        p = pred / f"{case.stem}.obj"
        if case.stem == "2_dir":
            p.mkdir()
        elif case.stem == "2_fifo":
            fifo(p)
        elif case.stem == "2_broken":
            p.symlink_to(pred / "nowhere.obj")
        elif case.stem == "2_loop":
            p.symlink_to(p.name)
        elif case.stem == "2_empty":
            p.write_bytes(b"")
        elif case.stem == "2_binary":
            p.write_bytes(np.random.default_rng(0).integers(0, 256, 5000, dtype=np.uint8).tobytes())
        else:
            shutil.copyfile(src2, p)
        if case.file.startswith(("gt", "scale")):  # these fail later than the keypoints are read
            np.savetxt(kp / f"{case.stem}.txt", kp2, fmt="%.17g")
        if case.file.startswith("gt") or case.stem in ("50", *[str(k) for k in range(12, 19)]):
            shutil.copytree(gt_reg / "2", gt_reg / case.stem)
            shutil.copyfile(gt_kp / "2.obj", gt_kp / f"{case.stem}.obj")
    # ground-truth problems
    (gt_kp / "4.obj").unlink()
    (gt_kp / "4.obj").mkdir()
    (gt_reg / "5" / "nose.obj").unlink()
    fifo(gt_reg / "5" / "nose.obj")
    shutil.rmtree(gt_reg / "6")
    (gt_kp / "7.obj").write_bytes(bytes(range(256)) * 20)
    (gt_kp / "8.obj").unlink()
    (gt_kp / "8.obj").symlink_to(gt_kp / "missing.obj")
    (gt_reg / "9" / "cheek.obj").unlink()
    (gt_reg / "9" / "cheek.obj").mkdir()
    # prediction keypoint problems
    fifo(kp / "2_kpfifo.txt")
    (kp / "2_kpdir.txt").mkdir()
    bad = kp2.copy()
    bad[5, 1] = np.nan
    np.savetxt(kp / "2_kpnan.txt", bad, fmt="%.17g")
    np.save(kp / "2_kppickle.npy", np.array([{"x": 1}] * 85, dtype=object), allow_pickle=True)
    np.savetxt(kp / "2_kpcols.txt", kp2[:, :2], fmt="%.17g")

    before = tree_state(inputs)
    run = realy_eval([*synth_bench.gt_args(keypoints=gt_kp, regions=gt_reg, scale=scale), "--prediction", str(pred),
                      "--prediction_keypoints", str(kp), *synth_bench.hifi3d_args(), "--no_plots", "--workers", "2"],
                     root / "out")
    return Batch(run, inputs, pred, kp, gt_kp, gt_reg, scale, np.array(real), before)


def test_batch_exit_code_inputs_and_no_leftovers(batch):
    assert batch.run.code == 1, batch.run.err
    assert tree_state(batch.root) == batch.before  # every input byte-identical, no FIFO opened or replaced
    assert leftovers(batch.run.save, batch.root) == []
    assert not [p for p in batch.run.save.rglob(".*")]
    assert "Traceback" not in batch.run.err


def test_batch_good_subjects_keep_their_own_scale(batch):
    """A blank and broken lines before line 30 do not shift subject 30's scale (np.loadtxt would)."""
    subjects = batch.run.subjects
    for stem, sid in GOOD.items():
        rec = subjects[stem]
        assert rec["status"] == "ok", rec["message"]
        assert rec["mm_per_unit"] == batch.scales[sid - 1]
        assert all(np.isfinite(rec["errors_mm"][r]) and 0 < rec["errors_mm"][r] < 10 for r in REGIONS), rec
    assert subjects["30"]["subject_id"] == 30 and subjects["1_side"]["subject_id"] == 1
    lines = (batch.run.save / "REALY_error.txt").read_text(encoding="utf-8").split("\n")
    assert lines[-1] == ""
    assert [ln.split("\t")[0] for ln in lines[:-1]] == ["1_side", "30"]
    assert all(len(ln.split("\t")) == 6 for ln in lines[:-1])
    assert sorted(p.name for p in (batch.run.save / "error_maps").iterdir()) == ["1_side", "30"]
    summary = json.loads((batch.run.save / "summary.json").read_text())
    assert summary["n_evaluated"] == 2 and summary["n_failed"] == len(BATCH)


def test_batch_hidden_prediction_skipped_with_a_warning(batch):
    assert "realy-eval: warning: " in batch.run.err and "hidden .obj file(s) skipped (.2.obj)" in batch.run.err
    assert ".2" not in batch.run.subjects


def test_batch_reports_have_one_line_per_record(batch):
    """No name or message splits a line of results.csv or summary.txt; results.json parses."""
    save = batch.run.save
    raw = (save / "results.csv").read_text(encoding="utf-8")
    assert "\r" not in raw
    rows = list(csv.DictReader(io.StringIO(raw)))
    assert len(raw.splitlines()) == 1 + len(rows)  # no quoted field spans lines
    for row in rows:
        for value in row.values():
            assert value is None or value.isprintable(), repr(value)
    failed_rows = [r for r in rows if r["status"] == "failed"]
    assert len(failed_rows) == len(BATCH)
    assert {r["subject"] for r in failed_rows} == {printable(c.stem) for c in BATCH}
    text = (save / "summary.txt").read_text(encoding="utf-8")
    lines = text.splitlines()
    assert len(lines) == 5 + 1 + len(BATCH) and all(ln.isprintable() for ln in lines)
    assert all(ln.startswith("  subject ") for ln in lines[6:])
    assert len(batch.run.results["subjects"]) == len(BATCH) + len(GOOD)


@pytest.mark.parametrize("case", BATCH, ids=[printable(c.stem) for c in BATCH])
def test_batch_subject(batch, case):
    stem = printable(case.stem)
    rec = batch.run.subjects[stem]
    msg = rec["message"]
    assert rec["status"] == "failed" and "errors_mm" not in rec
    assert rec["subject_id"] == case.subject_id
    assert msg.isprintable() and msg.startswith(f"subject {stem}: "), repr(msg)
    assert printable(str(batch.path_of(case))) in msg, msg
    for word in case.words:
        assert word in msg, (word, msg)
    assert "unexpected failure" not in msg and "Traceback" not in msg, msg  # a proper one-line input error
    assert f"  {msg}\n" in (batch.run.save / "summary.txt").read_text(encoding="utf-8")
    assert f"realy-eval: failed: {msg}\n" in batch.run.err
    assert not (batch.run.save / "error_maps" / stem).exists()


# ===================================================================== realy-eval: refused up front


@dataclass(frozen=True)
class Refused:
    name: str
    setup: Callable  # (tmp, bench) -> (flags to change, the path the message names or None)
    words: tuple[str, ...]


def _pred_copy(t: Path, bench) -> Path:
    p = t / "pred"
    p.mkdir(exist_ok=True)
    shutil.copyfile(bench.predictions / "1.obj", p / "1.obj")
    return p


def _file(path: Path, data: bytes | str = "x\n") -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    (path.write_bytes if isinstance(data, bytes) else path.write_text)(data)
    return path


def _dir(path: Path) -> Path:
    path.mkdir(parents=True, exist_ok=True)
    return path


def _scale(t: Path, data: bytes | str):
    p = _file(t / "metrical_scale.txt", data)
    return {"--scale_path": p}, p


def _topology_dir(t: Path, bench) -> Path:
    d = _dir(t / "topo")
    for name in ("HIFI3D.obj", "HIFI3D.txt"):
        (d / name).symlink_to(bench.realy_data / name)
    return d


def _fifo_topology(t: Path, bench) -> Path:
    d = _dir(t / "tf")
    (d / "HIFI3D.obj").symlink_to(bench.realy_data / "HIFI3D.obj")
    fifo(d / "HIFI3D.txt")
    return d


def _save_holding(t: Path, rel: str, make) -> tuple[dict, Path]:
    save = _dir(t / "out")
    make(save / rel)
    return {"--save": save}, save


def _unwritable_folder() -> Path | None:
    """A folder no one may write in, root included (sysfs), or None."""
    import tempfile

    try:
        fd, tmp = tempfile.mkstemp(dir="/sys")
    except OSError:
        return Path("/sys")
    os.close(fd)
    os.unlink(tmp)
    return None


UNWRITABLE = _unwritable_folder()

EVAL_REFUSED = [
    Refused("prediction-missing", lambda t, b: ({"--prediction": t / "nope"}, t / "nope"),
            ("prediction folder not found",)),
    Refused("prediction-is-file", lambda t, b: ({"--prediction": _file(t / "p.obj")}, t / "p.obj"),
            ("prediction folder is a file, not a folder",)),
    Refused("prediction-is-fifo", lambda t, b: ({"--prediction": fifo(t / "p")}, t / "p"), ("named pipe",)),
    Refused("prediction-only-hidden", lambda t, b: ({"--prediction": _file(t / "p" / ".1.obj").parent}, t / "p"),
            ("no .obj predictions", "hidden")),
    Refused("prediction-keypoints-missing", lambda t, b: ({"--prediction_keypoints": t / "kp"}, t / "kp"),
            ("--prediction_keypoints folder not found",)),
    Refused("prediction-keypoints-is-file", lambda t, b: ({"--prediction_keypoints": _file(t / "kp")}, t / "kp"),
            ("--prediction_keypoints folder is a file",)),
    Refused("gt-keypoints-missing", lambda t, b: ({"--REALY_HIFI3D_keypoints": t / "k"}, t / "k"),
            ("--REALY_HIFI3D_keypoints folder not found",)),
    Refused("gt-regions-missing", lambda t, b: ({"--REALY_scan_region": t / "r"}, t / "r"),
            ("--REALY_scan_region folder not found",)),
    Refused("gt-regions-is-file", lambda t, b: ({"--REALY_scan_region": _file(t / "r")}, t / "r"),
            ("--REALY_scan_region folder is a file",)),
    Refused("scale-missing", lambda t, b: ({"--scale_path": t / "s.txt"}, t / "s.txt"),
            ("metrical scale file (--scale_path) not found",)),
    Refused("scale-is-folder", lambda t, b: ({"--scale_path": _dir(t / "s.txt")}, t / "s.txt"),
            ("is a folder, not a file",)),
    Refused("scale-is-fifo", lambda t, b: ({"--scale_path": fifo(t / "s.txt")}, t / "s.txt"), ("named pipe",)),
    Refused("scale-two-columns", lambda t, b: _scale(t, "1.0 2.0\n3.0 4.0\n5.0 6.0\n"),
            ("no line holds a metrical scale", "2 values")),
    Refused("scale-empty", lambda t, b: _scale(t, ""), ("empty",)),
    Refused("scale-blank-lines-only", lambda t, b: _scale(t, "\n  \n\r\n"), ("empty",)),
    Refused("scale-binary", lambda t, b: _scale(t, b"1.5\n\x00\x00\x00\n"), ("binary",)),
    Refused("scale-not-utf8", lambda t, b: _scale(t, b"1.5\n\xe9\xe9\n"), ("not UTF-8",)),
    Refused("scale-words-only", lambda t, b: _scale(t, "abc\ndef\n"), ("no line holds a metrical scale",
                                                                      "not a number")),
    Refused("save-is-file", lambda t, b: ({"--save": _file(t / "out")}, t / "out"),
            ("--save exists and is a file",)),
    Refused("save-is-prediction", lambda t, b: ({"--prediction": _pred_copy(t, b), "--save": t / "pred"}, t / "pred"),
            ("--save is the input",)),
    Refused("save-holds-scale-file", lambda t, b: ({"--scale_path": _file(t / "gt" / "s.txt", b.scale.read_bytes()),
                                                    "--save": t / "gt"}, t / "gt"), ("--save contains the input",)),
    Refused("save-holds-topology", lambda t, b: ({"--template_dir": _topology_dir(t, b), "--save": t / "topo"},
                                                 t / "topo"), ("--save contains the input", "HIFI3D")),
    Refused("save-links-to-prediction",
            lambda t, b: ({"--prediction": _pred_copy(t, b), "--save": _link(t / "ln", t / "pred")}, t / "ln"),
            ("--save", "the input", "pred")),
    Refused("save-under-a-file", lambda t, b: ({"--save": _file(t / "f") / "out"}, t / "f"), ("cannot be made",)),
    Refused("save-holds-a-folder-named-like-a-report",
            lambda t, b: _save_holding(t, "REALY_error.txt", _dir), ("REALY_error.txt", "not a file")),
    Refused("save-holds-foreign-error-maps",
            lambda t, b: _save_holding(t, "error_maps/mine.txt", _file), ("error_maps", "did not write")),
    Refused("save-name-with-a-newline", lambda t, b: ({"--save": _file(t / "a\nb")}, t / "a\nb"),
            ("--save exists and is a file",)),
    Refused("topology-keypoints-fifo",
            lambda t, b: ({"--template_topology": "HIFI3D", "--template_dir": _fifo_topology(t, b)},
                          t / "tf" / "HIFI3D.txt"), ("keypoint file of topology 'HIFI3D'", "named pipe")),
    Refused("topology-unknown", lambda t, b: ({"--template_topology": "NOPE3D"}, None),
            ("unknown topology 'NOPE3D'",)),
    Refused("topology-mesh-is-folder",
            lambda t, b: ({"--template_topology": "X", "--template_dir": _dir(t / "x" / "X.obj").parent},
                          t / "x" / "X.obj"), ("is a folder, not a file",)),
    Refused("template-mask-fifo", lambda t, b: ({"--template_mask": fifo(t / "m.txt")}, t / "m.txt"),
            ("named pipe",)),
    Refused("template-mask-not-0-1", lambda t, b: ({"--template_mask": _file(t / "m.txt", "2\n" * 20481)},
                                                   t / "m.txt"), ("must be 0 or 1",)),
    Refused("template-mask-binary", lambda t, b: ({"--template_mask": _file(t / "m.txt", b"\xff\xfe\x00")},
                                                  t / "m.txt"), ("not text",)),
    Refused("workers-0", lambda t, b: ({"--workers": "0"}, None), ("--workers", "in [1, 256]")),
    Refused("workers-negative", lambda t, b: ({"--workers": "-3"}, None), ("--workers",)),
    Refused("workers-fraction", lambda t, b: ({"--workers": "1.5"}, None), ("--workers", "whole number")),
    Refused("workers-text", lambda t, b: ({"--workers": "two"}, None), ("--workers", "whole number")),
    Refused("workers-absurd", lambda t, b: ({"--workers": "100000"}, None), ("--workers", "256")),
    Refused("protocol-unknown", lambda t, b: ({"--protocol": "nope"}, None), ("--protocol", "invalid choice")),
    Refused("prediction-flag-missing", lambda t, b: ({"--prediction": None}, None), ("--prediction",)),
]
if UNWRITABLE is not None:
    EVAL_REFUSED.append(Refused("save-unwritable", lambda t, b: ({"--save": UNWRITABLE / "out"}, UNWRITABLE / "out"),
                                ("cannot write",)))


def _link(link: Path, target: Path) -> Path:
    link.symlink_to(target, target_is_directory=True)
    return link


def _argv(bench, t: Path, flags: dict) -> list[str]:
    base = {"--REALY_HIFI3D_keypoints": bench.keypoints, "--REALY_scan_region": bench.regions,
            "--scale_path": bench.scale, "--prediction": bench.predictions, "--template_topology": "HIFI3D",
            "--template_dir": bench.realy_data, "--save": t / "out"}
    base.update(flags)
    argv = []
    for flag, value in base.items():
        if value is not None:
            argv += [flag, str(value)]
    return [*argv, "--quiet", "--no_plots"]


@pytest.fixture(scope="module")
def bench_state(synth_bench):
    return tree_state(synth_bench.root)


@pytest.mark.parametrize("case", EVAL_REFUSED, ids=[c.name for c in EVAL_REFUSED])
def test_eval_refused_up_front(synth_bench, bench_state, tmp_path, capsys, case):
    t = tmp_path / "case"
    t.mkdir()
    flags, named = case.setup(t, synth_bench)
    save = Path(flags.get("--save", t / "out"))
    had_save = os.path.lexists(save)
    before = tree_state(t)
    code, out, err = call(_argv(synth_bench, t, flags), capsys)
    assert code == 2, err
    line = one_error_line(err, "realy-eval")
    for word in case.words:
        assert word in line, (word, line)
    if named is not None:
        assert printable(str(named)) in line, line
    assert out == ""
    assert tree_state(t) == before  # inputs (and a pre-existing --save) untouched
    assert had_save or not os.path.lexists(save)  # refused up front: no output folder made
    assert leftovers(t) == []
    assert tree_state(synth_bench.root) == bench_state


# ================================================================= realy-eval: unexpected failures


def test_unexpected_failure_of_a_subject_is_one_line_with_a_log(synth_bench, tmp_path, capsys, monkeypatch):
    """A bug (here: an exception in the evaluation) fails that subject in one line naming it, the file
    and the log file that holds the traceback; the other subjects go on (exit code 1)."""
    import realy_eval.cli as cli

    real = cli.evaluate_subject

    def evaluate(vertices, topology, gt, protocol, subject=None, **kw):
        if subject == "2":
            raise ZeroDivisionError("boom\nsecond line")
        return real(vertices, topology, gt, protocol, subject=subject, **kw)

    monkeypatch.setattr(cli, "evaluate_subject", evaluate)
    monkeypatch.setenv("REALY_LOG_DIR", str(tmp_path / "logs"))
    pred = _dir(tmp_path / "pred")
    for sid in ("1", "2"):
        shutil.copyfile(synth_bench.predictions / f"{sid}.obj", pred / f"{sid}.obj")
    save = tmp_path / "out"
    code, _, err = call(_argv(synth_bench, tmp_path, {"--prediction": pred, "--save": save, "--workers": "1"})
                        + ["--no_error_maps"], capsys)
    assert code == 1, err
    subjects = {s["subject"]: s for s in json.loads((save / "results.json").read_text())["subjects"]}
    assert subjects["1"]["status"] == "ok"
    msg = subjects["2"]["message"]
    assert msg.startswith(f"subject 2: {pred / '2.obj'}: unexpected failure (ZeroDivisionError: boom second line); "
                          "the traceback is in "), msg
    log = Path(msg.rsplit("the traceback is in ", 1)[1])
    assert log.parent == tmp_path / "logs" and "Traceback" in log.read_text() and "ZeroDivisionError" in log.read_text()
    assert f"realy-eval: failed: {msg}\n" in err and "Traceback" not in err


def test_unexpected_failure_outside_a_subject_keeps_nothing(synth_bench, tmp_path, capsys, monkeypatch):
    """A bug while writing the reports: exit code 1, one line naming the log file, and no --save
    (nothing half-written is kept; the staging folder is gone)."""
    import realy_eval.cli as cli

    def broken(*args, **kw):
        raise RuntimeError("report writer bug")

    monkeypatch.setattr(cli, "write_reports", broken)
    monkeypatch.setenv("REALY_LOG_DIR", str(tmp_path / "logs"))
    pred = _dir(tmp_path / "pred")
    (pred / "abc.obj").write_text("v 0 0 0\n")  # fails at once: the run gets to the reports quickly
    save = tmp_path / "out"
    code, out, err = call(_argv(synth_bench, tmp_path, {"--prediction": pred, "--save": save}), capsys)
    assert code == 1, err
    line = one_error_line(err, "realy-eval")
    assert f"{save}: unexpected failure (RuntimeError: report writer bug); the traceback is in " in line, line
    assert Path(line.rsplit("the traceback is in ", 1)[1]).is_file()
    assert not save.exists() and out == ""


def _worker_dies(stem: str, path: str):  # a pool task that ends its worker process (as the OOM killer would)
    os._exit(3)


def test_a_worker_that_dies_fails_its_subjects_in_one_line(synth_bench, tmp_path, capsys, monkeypatch):
    import realy_eval.cli as cli

    monkeypatch.setattr(cli, "evaluate_one", _worker_dies)
    pred = _dir(tmp_path / "pred")
    for sid in ("1", "2", "3"):
        shutil.copyfile(synth_bench.predictions / f"{sid}.obj", pred / f"{sid}.obj")
    save = tmp_path / "out"
    code, _, err = call(_argv(synth_bench, tmp_path, {"--prediction": pred, "--save": save, "--workers": "2"}), capsys)
    assert code == 1, err
    subjects = json.loads((save / "results.json").read_text())["subjects"]
    assert [s["subject"] for s in subjects] == ["1", "2", "3"]
    for s in subjects:
        assert s["status"] == "failed"
        assert s["message"] == (f"subject {s['subject']}: {pred / (s['subject'] + '.obj')}: the worker process "
                                "evaluating it stopped (killed, out of memory or crashed); run with --workers 1 to "
                                "see which subject causes it")
    assert "Traceback" not in err and leftovers(save) == []


# ====================================================================== realy-eval basis


def grid_mesh(nx: int = 15, ny: int = 12):
    from realy_build.core.mesh import Mesh

    x, y = np.meshgrid(np.linspace(-1, 1, nx), np.linspace(-1, 1, ny))
    v = np.stack([x.ravel() * 60, y.ravel() * 70, 30 * np.cos(x.ravel()) * np.cos(y.ravel())], axis=1)
    idx = np.arange(nx * ny).reshape(ny, nx)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
    f = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return Mesh(v, f)


def write_meshes(folder: Path, m: int, seed: int = 0, nx: int = 15, ny: int = 12) -> Path:
    from realy_build.core.obj import write_obj

    base = grid_mesh(nx, ny)
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    for i in range(m):
        bump = np.sin(base.vertices / 40.0 @ rng.normal(size=(3, 3))) * rng.normal(size=3) * 3
        write_obj(folder / f"mesh_{i:03d}.obj", base.copy(base.vertices + bump))
    return folder


@pytest.fixture(scope="module")
def basis_inputs(tmp_path_factory) -> Path:
    from realy_build.core.obj import write_obj

    root = tmp_path_factory.mktemp("basis_inputs")
    write_meshes(root / "meshes", 5)
    write_obj(root / "template.obj", grid_mesh())
    write_obj(root / "other.obj", grid_mesh(10, 10))
    (root / "kp.txt").write_text("0\n7\n90\n179\n")
    return root


def basis_argv(inputs: Path, t: Path, flags: dict) -> list[str]:
    """Fast defaults first (a flag given twice: argparse keeps the last, the case's)."""
    base = {"--meshes": inputs / "meshes", "--out": t / "model.npz"}
    base.update(flags)
    argv = ["basis", "--quiet", "--no-measures", "--show", "1", "--plot", "projection"]
    for flag, value in base.items():
        if value is not None:
            argv += [flag, str(value)]
    return argv


def _meshes(t: Path, make) -> Path:
    d = _dir(t / "m")
    make(d)
    return d


def _copy_meshes(inputs: Path, dst: Path, n: int = 5) -> Path:
    dst.mkdir(parents=True, exist_ok=True)
    for p in sorted((inputs / "meshes").iterdir())[:n]:
        shutil.copyfile(p, dst / p.name)
    return dst


def _identical(d: Path) -> None:
    from realy_build.core.obj import write_obj

    for i in range(3):
        write_obj(d / f"same_{i}.obj", grid_mesh())


BASIS_REFUSED = [
    Refused("meshes-missing", lambda t, i: ({"--meshes": t / "nope"}, t / "nope"),
            ("mesh folder (--meshes) not found",)),
    Refused("meshes-is-file", lambda t, i: ({"--meshes": _file(t / "m")}, t / "m"), ("is a file, not a folder",)),
    Refused("meshes-empty", lambda t, i: ({"--meshes": _dir(t / "m")}, t / "m"), ("no meshes",)),
    Refused("meshes-only-hidden", lambda t, i: ({"--meshes": _file(t / "m" / ".a.obj").parent}, t / "m"),
            ("no meshes",)),
    Refused("meshes-one", lambda t, i: ({"--meshes": _copy_meshes(i, t / "m", 1)}, t / "m"),
            ("at least two meshes", "has 1")),
    Refused("meshes-entry-is-folder", lambda t, i: ({"--meshes": _dir(_copy_meshes(i, t / "m") / "x.obj").parent},
                                                    t / "m" / "x.obj"), ("mesh is a folder, not a file",)),
    Refused("meshes-entry-is-fifo", lambda t, i: ({"--meshes": fifo(_copy_meshes(i, t / "m") / "x.obj").parent},
                                                  t / "m" / "x.obj"), ("named pipe",)),
    Refused("meshes-entry-broken-link",
            lambda t, i: ({"--meshes": _meshes(t, lambda d: (_copy_meshes(i, d), (d / "z.ply").symlink_to("no.ply")))},
                          t / "m" / "z.ply"), ("broken symbolic link",)),
    Refused("meshes-other-topology",
            lambda t, i: ({"--meshes": _meshes(t, lambda d: (_copy_meshes(i, d),
                                                             shutil.copyfile(i / "other.obj", d / "mesh_002.obj")))},
                          t / "m" / "mesh_002.obj"), ("100 vertices", "not the same topology")),
    Refused("meshes-identical", lambda t, i: ({"--meshes": _meshes(t, _identical)}, t / "m"), ("identical",)),
    Refused("out-is-folder", lambda t, i: ({"--out": _dir(t / "model.npz")}, t / "model.npz"),
            ("--out is a folder",)),
    Refused("out-mat-is-folder", lambda t, i: ({"--out": _dir(t / "model.mat").with_suffix(".npz")}, t / "model.mat"),
            ("is a folder",)),
    Refused("out-under-a-file", lambda t, i: ({"--out": _file(t / "f") / "model.npz"}, t / "f"), ("--out",)),
    Refused("out-meshes-folder-is-the-input",
            lambda t, i: ({"--meshes": _copy_meshes(i, t / "model_meshes"), "--out": t / "model.npz"},
                          t / "model_meshes"), ("model_meshes", "the input")),
    Refused("out-meshes-folder-holds-the-template",
            lambda t, i: ({"--template": _file(t / "model_meshes" / "t.obj", (i / "template.obj").read_bytes())},
                          t / "model_meshes"), ("contains the input",)),
    Refused("out-meshes-folder-not-ours", lambda t, i: ({"--out": _file(t / "model_meshes" / "notes.txt").parent.parent
                                                         / "model.npz"}, t / "model_meshes"),
            ("not an output of realy-eval basis",)),
    Refused("out-hidden-name", lambda t, i: ({"--out": t / ".npz"}, None), ("--out name", "starts with '.'")),
    Refused("out-unprintable-name", lambda t, i: ({"--out": t / "a\nb.npz"}, None), ("--out name", "unprintable")),
    Refused("template-missing", lambda t, i: ({"--template": t / "t.obj"}, t / "t.obj"),
            ("--template mesh not found",)),
    Refused("template-other-topology", lambda t, i: ({"--template": i / "other.obj"}, i / "other.obj"),
            ("topology differs",)),
    Refused("keypoints-without-template", lambda t, i: ({"--template-keypoints": i / "kp.txt"}, None),
            ("--template-keypoints needs --template",)),
    Refused("keypoints-past-the-mesh",
            lambda t, i: ({"--template": i / "template.obj", "--template-keypoints": _file(t / "k.txt", "0\n7\n500\n")},
                          t / "k.txt"), ("keypoint 3 is vertex 500", "180 vertices")),
    Refused("keypoints-negative",
            lambda t, i: ({"--template": i / "template.obj", "--template-keypoints": _file(t / "k.txt", "-1\n")},
                          t / "k.txt"), ("keypoint 1 is vertex -1",)),
    Refused("keypoints-not-integers",
            lambda t, i: ({"--template": i / "template.obj", "--template-keypoints": _file(t / "k.txt", "0\n1.5\n")},
                          t / "k.txt"), ("line 2", "'1.5' is not a vertex index")),
    Refused("keypoints-empty",
            lambda t, i: ({"--template": i / "template.obj", "--template-keypoints": _file(t / "k.txt", "# none\n")},
                          t / "k.txt"), ("no keypoints",)),
    Refused("keypoints-fifo",
            lambda t, i: ({"--template": i / "template.obj", "--template-keypoints": fifo(t / "k.txt")}, t / "k.txt"),
            ("named pipe",)),
    Refused("keypoints-triangle-past-the-mesh",
            lambda t, i: ({"--template": i / "template.obj",
                           "--template-keypoints": _file(t / "k.txt", "[[999, 0.2, 0.3]]")}, t / "k.txt"),
            ("triangle 999",)),
    Refused("plot-render-without-renderer", lambda t, i: ({"--plot": "render"}, None),
            ("--plot render needs a renderer",)),
    *[Refused(f"number{flag}={value}", lambda t, i, flag=flag, value=value: ({flag: value}, None), (flag, *words))
      for flag, value, words in [
          ("--variance", "0", ("in (0, 1]",)), ("--variance", "1.5", ("in (0, 1]",)),
          ("--variance", "nan", ("finite",)), ("--variance", "most", ("a number",)),
          ("--components", "0", ("at least 1",)), ("--components", "2.5", ("whole number",)),
          ("--mm-per-unit", "-10", ()), ("--mm-per-unit", "0", ()), ("--mm-per-unit", "inf", ("finite",)),
          ("--folds", "1", ("at least 2",)), ("--samples", "0", ()), ("--samples", "1000000000", ("10000",)),
          ("--show", "-1", ()), ("--show", "1000", ("20",)), ("--seed", "-1", ()), ("--seed", "x", ("whole number",)),
      ]],
]
if UNWRITABLE is not None:
    BASIS_REFUSED.append(Refused("out-unwritable", lambda t, i: ({"--out": UNWRITABLE / "model.npz"}, None),
                                 ("cannot write",)))


@pytest.fixture(scope="module")
def basis_state(basis_inputs):
    return tree_state(basis_inputs)


def _outputs(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith(("model", ".model"))) if folder.is_dir() else []


@pytest.mark.parametrize("case", BASIS_REFUSED, ids=[c.name for c in BASIS_REFUSED])
def test_basis_refused(basis_inputs, basis_state, tmp_path, capsys, case):
    t = tmp_path / "case"
    t.mkdir()
    flags, named = case.setup(t, basis_inputs)
    before = tree_state(t)
    existing = _outputs(t)
    code, out, err = call(basis_argv(basis_inputs, t, flags), capsys)
    assert code == 2, err
    line = one_error_line(err, "realy-eval basis")
    for word in case.words:
        assert word in line, (word, line)
    if named is not None:
        assert printable(str(named)) in line, line
    assert out == ""
    assert tree_state(t) == before and _outputs(t) == existing  # nothing written, nothing replaced
    assert leftovers(t) == []
    assert tree_state(basis_inputs) == basis_state


def test_basis_more_components_than_meshes_give_says_so(basis_inputs, tmp_path, capsys):
    meshes = _copy_meshes(basis_inputs, tmp_path / "m", 3)
    code, out, err = call(basis_argv(basis_inputs, tmp_path, {"--meshes": meshes, "--components": "50"}), capsys)
    assert code == 0, err
    warning = [ln for ln in err.splitlines() if ln.startswith("realy-eval basis: warning: ")]
    assert len(warning) == 1 and "--components 50" in warning[0] and "3 meshes" in warning[0], err
    assert "the basis has 2" in warning[0]
    assert np.load(tmp_path / "model.npz")["components"].shape[0] == 2
    assert "-> 2 components" in out


def test_basis_two_meshes_skip_the_measures_with_a_warning(basis_inputs, tmp_path, capsys):
    meshes = _copy_meshes(basis_inputs, tmp_path / "m", 2)
    argv = [a for a in basis_argv(basis_inputs, tmp_path, {"--meshes": meshes}) if a != "--no-measures"]
    code, _, err = call(argv, capsys)
    assert code == 0, err
    assert "realy-eval basis: warning: the measures need at least 3 meshes" in err
    report = json.loads((tmp_path / "model_report.json").read_text())
    assert report["n_meshes"] == 2 and "measures" not in report


def test_basis_out_inside_meshes_and_rerun_over_its_own_output(basis_inputs, tmp_path, capsys):
    """--out inside --meshes: the outputs are never read back as meshes (only the folder's own
    files are, hidden ones skipped), and the rerun may replace NAME_meshes/ (it carries the
    marker); stale staging of dead processes beside --out is removed."""
    meshes = _copy_meshes(basis_inputs, tmp_path / "m", 4)
    dead = 2 ** 22 + 12345  # above the default pid_max: no such process
    (meshes / f".model.partial-{dead}").mkdir()
    (meshes / f".model.partial-{dead}" / "model.npz").write_bytes(b"half")
    (meshes / f".model.npz.part-{dead}.abc").write_bytes(b"half")
    flags = {"--meshes": meshes, "--out": meshes / "model.npz"}
    for _ in range(2):
        before = {k: v for k, v in tree_state(meshes).items() if k.startswith("mesh_")}
        code, out, err = call(basis_argv(basis_inputs, tmp_path, flags), capsys)
        assert code == 0, err
        assert "basis: 4 meshes x 180 vertices" in out
        assert {k: v for k, v in tree_state(meshes).items() if k.startswith("mesh_")} == before
        assert leftovers(meshes) == []
    assert sorted(p.name for p in (meshes / "model_meshes").iterdir()) == [".realy-output", "mean.obj",
                                                                          "pc1_minus3sd.obj", "pc1_plus3sd.obj"]
