"""`realy-build` (synth, wrap, masks, align) against malformed and hostile arguments and inputs.

A generated corpus: every case runs the command in-process and asserts the exit code, the one
error line (``realy-build CMD: error: ...``, naming the flag, file or subject and the problem, no
traceback), that the inputs are byte-identical afterwards (sha256) and that nothing was written
(the case's scratch folder hashes the same before and after: no output, no staging folder, no
folder made). Then the paths the corpus cannot show cheaply: a batch of align whose bad subjects
fail while the good one is aligned, the last line of defence (an unexpected exception: one line
and a log file), and outputs that appear only when a command succeeded.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import shutil
import stat
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

ANCHORS = Path(__file__).resolve().parents[2] / "shared" / "anchors"
REALY_DATA = ANCHORS / "realy_data"
MENPO = ANCHORS / "menpo3d_data"
TRIANGLE = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"

pytestmark = pytest.mark.skipif(not (REALY_DATA / "HIFI3D.obj").is_file() or not (MENPO / "template.ply").is_file(),
                                reason=f"reference data not found at {ANCHORS}")


# ------------------------------------------------------------------------------------ helpers

def tree_digest(root: Path) -> dict[str, str]:
    """Every entry under ``root`` (hidden ones too): sha256 of regular files, the kind of others
    (FIFOs are never opened)."""
    out: dict[str, str] = {}
    if not os.path.lexists(root):
        return out
    for dirpath, dirnames, filenames in os.walk(root):
        for name in dirnames + filenames:
            p = Path(dirpath) / name
            st = os.lstat(p)
            rel = str(p.relative_to(root))
            if stat.S_ISREG(st.st_mode):
                out[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
            elif stat.S_ISDIR(st.st_mode):
                out[rel] = "dir"
            else:
                out[rel] = f"mode {stat.S_IFMT(st.st_mode):o}"
    return out


@dataclass
class Result:
    code: int
    out: str
    err: str

    def lines(self, prog: str) -> list[str]:
        return [ln for ln in self.err.splitlines() if ln.startswith(prog)]


def run_build(argv: list[str]) -> Result:
    from realy_build.cli import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main(argv)
        except SystemExit as exc:  # argparse: a flag that cannot be parsed
            code = exc.code
    return Result(int(code), out.getvalue(), err.getvalue())


@dataclass
class World:
    """Inputs shared by the corpus (never written to) and the template arguments."""

    inputs: Path
    scan: Path
    retopo: Path
    keypoints: Path
    masks: Path
    mm_per_unit: float

    @property
    def hifi3d(self) -> list[str]:
        return ["--template", "hifi3d", "--realy-data", str(REALY_DATA)]

    @property
    def menpo(self) -> list[str]:
        return ["--template", str(MENPO / "template.ply"), "--template-keypoints", str(MENPO / "template.ljson")]

    def synth(self, out: Path, *extra: str) -> list[str]:
        return ["synth", *self.hifi3d, "--masks", str(self.masks), "--out", str(out), "-n", "1", "--density", "1",
                "--quiet", *extra]

    def wrap(self, out: Path, *extra: str, scan: Path | None = None, landmarks: Path | None = None) -> list[str]:
        return ["wrap", "--scan", str(scan or self.scan), "--scan-landmarks", str(landmarks or self.keypoints),
                *self.hifi3d, "--template-masks", str(self.masks), "--out", str(out),
                "--mm-per-unit", repr(self.mm_per_unit), *extra]

    def masks_args(self, out: Path, subject: str = "1", *extra: str, scan: Path | None = None,
                   retopo: Path | None = None) -> list[str]:
        return ["masks", "--scan", str(scan or self.scan), "--retopo", str(retopo or self.retopo), *self.hifi3d,
                "--template-masks", str(self.masks), "--subject", subject, "--out", str(out), *extra]

    def align(self, out: Path, scans: list[Path], *extra: str) -> list[str]:
        return ["align", "--scan", *map(str, scans), *self.menpo, "--out", str(out), "--quiet", *extra]


@pytest.fixture(scope="module")
def world(synth_bench, tmp_path_factory, anchors_before) -> World:
    """One synthetic subject's scan, S_L and keypoints, and the template masks, copied from the
    shared benchmark into a folder of their own."""
    inputs = tmp_path_factory.mktemp("malformed_inputs")
    root = synth_bench.root
    shutil.copyfile(root / "ground_truth" / "1" / "scan.obj", inputs / "scan.obj")
    shutil.copyfile(root / "ground_truth" / "1" / "retopo.obj", inputs / "retopo.obj")
    shutil.copyfile(root / "REALY_HIFI3D_keypoints" / "1.obj", inputs / "keypoints.obj")
    shutil.copytree(root / "template_masks", inputs / "template_masks")
    mm = float(np.loadtxt(root / "metrical_scale.txt")[0])
    return World(inputs, inputs / "scan.obj", inputs / "retopo.obj", inputs / "keypoints.obj",
                 inputs / "template_masks", mm)


@pytest.fixture(scope="module")
def anchors_before():
    files = [REALY_DATA / "HIFI3D.obj", REALY_DATA / "HIFI3D.txt", MENPO / "template.ply", MENPO / "template.ljson"]
    return {str(f): hashlib.sha256(f.read_bytes()).hexdigest() for f in files}


# -------------------------------------------------------------------------------------- corpus

@dataclass
class Case:
    argv: list[str]
    code: int = 2
    words: tuple[str, ...] = ()  # each appears in the error line (case-sensitive)
    failed_lines: int = 0  # align batches: this many "[k/n] FAILED" lines instead of one error line


Setup = Callable[[World, Path], Case]  # (world, scratch folder) -> the case, its files made in scratch
CASES: dict[str, Setup] = {}


def case(name: str):
    def register(fn: Setup) -> Setup:
        assert name not in CASES, name
        CASES[name] = fn
        return fn
    return register


def _file(path: Path, text: str = "x\n") -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def _fake_benchmark(root: Path) -> Path:
    """A real benchmark's layout (no marker): what synth and masks must leave alone."""
    _file(root / "REALY_scan_region" / "1" / "nose.obj", TRIANGLE)
    _file(root / "REALY_HIFI3D_keypoints" / "1.obj", "v 1 2 3\n")
    _file(root / "metrical_scale.txt", "9.1\n8.7\n")
    return root


# ---- numbers: every numeric flag, for type, finiteness and range
NUMBERS = {
    "synth": {"-n": ["0", "-1", "2.5", "x", "nan", "100000"], "--density": ["0", "-1", "1.5", "99", "inf"],
              "--holes": ["-1", "0.5", "1000"], "--noise-mm": ["-1", "nan", "inf", "-inf", "1e9", "abc"],
              "--seed": ["-1", "1.5", "x"]},
    "wrap": {"--mm-per-unit": ["-10", "0", "nan", "inf", "x"], "--flag-threshold-mm": ["0", "-1", "nan"],
             "--face-margin-mm": ["-1", "inf", "1e6"]},
    "align": {"--resolution": ["10", "1e9", "x"], "--max-iterations": ["0", "-1"],
              "--tol-rotation-deg": ["0", "nan"], "--tol-translation-mm": ["-1", "inf"], "--tol-scale": ["0"],
              "--scan-unit-mm": ["0", "-1"]},
}


def _number_case(command: str, flag: str, value: str) -> Setup:
    def setup(w: World, s: Path) -> Case:
        given = [f"{flag}={value}"] if value == "-inf" else [flag, value]  # argparse reads "-inf" as an option
        if command == "synth":
            argv = w.synth(s / "out", *given)
        elif command == "wrap":
            argv = [a for a in w.wrap(s / "out") if a not in ("--mm-per-unit", repr(w.mm_per_unit))] + given
        else:
            argv = w.align(s / "out", [w.scan], *given)
        shown = "-n/--subjects" if flag == "-n" else flag
        return Case(argv, 2, (f"argument {shown}:", "must be", "--help"))
    return setup


for _cmd, _flags in NUMBERS.items():
    for _flag, _values in _flags.items():
        for _value in _values:
            case(f"{_cmd} {_flag} {_value}")(_number_case(_cmd, _flag, _value))


# ---- ids that become file names
BAD_IDS = {"empty": ("", "is empty"), "dot": (".", "names a folder"), "dotdot": ("..", "names a folder"),
           "parent": ("../x", "path separator"), "slash": ("a/b", "path separator"),
           "hidden": (".hidden", "starts with '.'"), "newline": ("a\nb", "unprintable"),
           "tab": ("a\tb", "unprintable")}

for _name, (_value, _words) in BAD_IDS.items():
    case(f"masks --subject {_name}")(
        lambda w, s, v=_value, words=_words: Case(w.masks_args(s / "L", v), 2, ("--subject", words)))
    case(f"wrap --subject {_name}")(
        lambda w, s, v=_value, words=_words: Case(w.wrap(s / "out", "--subject", v), 2, ("--subject", words)))


@case("masks --subject too long")
def _(w, s):
    return Case(w.masks_args(s / "L", "a" * 240), 2, ("--subject", "240 bytes long"))


@case("wrap a scan named ...obj (stem '..') without --subject")
def _(w, s):
    scan = _file(s / "in" / "...obj", TRIANGLE)
    return Case(w.wrap(s / "out", scan=scan), 2, ("...obj", "names a folder", "--subject"))


# ---- synth: output paths and inputs
@case("synth --out an existing file")
def _(w, s):
    return Case(w.synth(_file(s / "afile")), 2, ("afile", "--out exists and is a file"))


@case("synth --out below a file")
def _(w, s):
    _file(s / "afile")
    return Case(w.synth(s / "afile" / "bench"), 2, ("--out cannot be made", "is a file"))


@case("synth --out the file system root")
def _(w, s):
    return Case(w.synth(Path("/")), 2, ("--out", "root of the file system"))


@case("synth --out empty")
def _(w, s):
    return Case(["synth", *w.hifi3d, "--out", "", "-n", "1"], 2, ("argument --out", "is empty"))


@case("synth --out the folder of its template masks")
def _(w, s):
    return Case(w.synth(w.inputs), 2, ("--out contains the input", "template_masks"))


@case("synth --out a real benchmark")
def _(w, s):
    return Case(w.synth(_fake_benchmark(s / "real")), 2, ("real", "not an output of realy-build synth"))


@case("synth --out a read-only folder")
def _(w, s):
    if os.geteuid() == 0:
        pytest.skip("root writes into read-only folders (the 'below a file' case shows 'cannot write')")
    (s / "ro").mkdir()
    os.chmod(s / "ro", 0o555)
    return Case(w.synth(s / "ro" / "bench"), 2, ("--out: cannot write",))


@case("synth --predictions equals --out")
def _(w, s):
    return Case(w.synth(s / "b", "--predictions", str(s / "b")), 2, ("--predictions is the benchmark folder",))


@case("synth --predictions inside the benchmark's ground truth")
def _(w, s):
    return Case(w.synth(s / "b", "--predictions", str(s / "b" / "ground_truth" / "p")), 2,
                ("--predictions lies inside the benchmark's own ground_truth",))


@case("synth --predictions holding --out")
def _(w, s):
    return Case(w.synth(s / "p" / "b", "--predictions", str(s / "p")), 2, ("--predictions holds the benchmark",))


@case("synth --predictions deep inside the benchmark")
def _(w, s):
    return Case(w.synth(s / "b", "--predictions", str(s / "b" / "results" / "p")), 2,
                ("--predictions inside the benchmark folder must be a folder directly in it",))


@case("synth --predictions a folder of the user's inside an earlier benchmark")
def _(w, s):
    _file(s / "b" / ".realy-output", "realy-build synth\n")
    _file(s / "b" / "results" / "mine.txt")
    return Case(w.synth(s / "b", "--predictions", str(s / "b" / "results")), 2,
                ("results", "--predictions exists and is not an output of realy-build synth"))


@case("synth --predictions a folder of other predictions")
def _(w, s):
    _file(s / "mine" / "1.obj", TRIANGLE)
    return Case(w.synth(s / "b", "--predictions", str(s / "mine")), 2,
                ("mine", "--predictions exists and is not an output of realy-build synth"))


@case("synth --masks missing")
def _(w, s):
    argv = w.synth(s / "b")
    argv[argv.index("--masks") + 1] = str(s / "nomasks")
    return Case(argv, 2, ("nomasks", "template masks folder not found"))


@case("synth --masks a file")
def _(w, s):
    argv = w.synth(s / "b")
    argv[argv.index("--masks") + 1] = str(_file(s / "masks.txt"))
    return Case(argv, 2, ("masks.txt", "is a file, not a folder"))


@case("synth --template-keypoints a FIFO")
def _(w, s):
    os.mkfifo(s / "kp.txt")
    return Case(w.synth(s / "b", "--template-keypoints", str(s / "kp.txt")), 2, ("kp.txt", "named pipe"))


@case("synth --template missing")
def _(w, s):
    argv = ["synth", "--template", str(s / "none.obj"), "--out", str(s / "b"), "-n", "1"]
    return Case(argv, 2, ("none.obj", "template not found"))


@case("synth --realy-data missing")
def _(w, s):
    argv = ["synth", "--template", "hifi3d", "--realy-data", str(s / "nodata"), "--out", str(s / "b"), "-n", "1"]
    return Case(argv, 2, ("nodata", "not found"))


@case("synth hifi3d without --realy-data")
def _(w, s):
    return Case(["synth", "--template", "hifi3d", "--out", str(s / "b"), "-n", "1"], 2, ("realy_data",))


# ---- wrap: inputs and outputs
@case("wrap --scan missing")
def _(w, s):
    return Case(w.wrap(s / "out", scan=s / "none.obj"), 2, ("subject none", "none.obj", "scan not found"))


@case("wrap --scan a folder")
def _(w, s):
    (s / "dir.obj").mkdir()
    return Case(w.wrap(s / "out", scan=s / "dir.obj"), 2, ("dir.obj", "is a folder"))


@case("wrap --scan a FIFO")
def _(w, s):
    os.mkfifo(s / "pipe.obj")
    return Case(w.wrap(s / "out", scan=s / "pipe.obj"), 2, ("pipe.obj", "named pipe"))


@case("wrap --scan a symlink loop")
def _(w, s):
    os.symlink("loop.obj", s / "loop.obj")
    return Case(w.wrap(s / "out", scan=s / "loop.obj"), 2, ("loop.obj", "symbolic link loop"))


@case("wrap --scan-landmarks missing")
def _(w, s):
    return Case(w.wrap(s / "out", landmarks=s / "nolm.txt"), 2, ("nolm.txt", "not found"))


@case("wrap a one-triangle scan")
def _(w, s):
    scan = _file(s / "in" / "tri.obj", TRIANGLE)
    return Case(w.wrap(s / "out", scan=scan), 2, ("subject tri", "tri.obj", "3 vertices and 1 faces"))


@case("wrap 68 landmarks for an 85-keypoint template")
def _(w, s):
    lm = s / "in" / "lm68.txt"
    lm.parent.mkdir()
    np.savetxt(lm, np.loadtxt(w.keypoints, usecols=(1, 2, 3))[:68])
    return Case(w.wrap(s / "out", "--subject", "1", landmarks=lm), 2,
                ("subject 1", "lm68.txt", "68 scan landmarks but the template has 85"))


@case("wrap landmarks in another frame")
def _(w, s):
    lm = s / "in" / "far.txt"
    lm.parent.mkdir()
    np.savetxt(lm, np.loadtxt(w.keypoints, usecols=(1, 2, 3)) + 100.0)
    return Case(w.wrap(s / "out", "--subject", "1", landmarks=lm), 2, ("far.txt", "scan landmarks lie within"))


@case("wrap --out an existing file")
def _(w, s):
    return Case(w.wrap(_file(s / "afile")), 2, ("--out exists and is a file",))


@case("wrap --out below a file")
def _(w, s):
    _file(s / "afile")
    return Case(w.wrap(s / "afile" / "w"), 2, ("--out cannot be made",))


@case("wrap --out the scan's folder")
def _(w, s):
    return Case(w.wrap(w.inputs), 2, ("--out contains the input",))


# ---- masks: outputs that are not its own, and inputs
@case("masks --out the scan's folder")
def _(w, s):
    return Case(w.masks_args(w.inputs), 2, ("--out contains the input",))


@case("masks --out an existing file")
def _(w, s):
    return Case(w.masks_args(_file(s / "afile")), 2, ("--out exists and is a file",))


@case("masks --out below a file")
def _(w, s):
    _file(s / "afile")
    return Case(w.masks_args(s / "afile" / "L"), 2, ("--out cannot be made",))


@case("masks --out the file system root")
def _(w, s):
    return Case(w.masks_args(Path("/")), 2, ("root of the file system",))


@case("masks into a real benchmark's subject")
def _(w, s):
    return Case(w.masks_args(_fake_benchmark(s / "real")), 2,
                ("REALY_scan_region/1", "region folder exists and is not an output of realy-build masks"))


@case("masks over a keypoint file of a real benchmark")
def _(w, s):
    _file(s / "real" / "REALY_HIFI3D_keypoints" / "7.obj", "v 1 2 3\n")
    return Case(w.masks_args(s / "real", "7"), 2, ("7.obj", "keypoint file exists and is not an output"))


@case("masks REALY_scan_region is a file")
def _(w, s):
    _file(s / "L" / "REALY_scan_region")
    return Case(w.masks_args(s / "L"), 2, ("REALY_scan_region", "is not a folder"))


@case("masks --retopo not in the template's topology")
def _(w, s):
    return Case(w.masks_args(s / "L", retopo=w.scan), 2, ("subject 1", "scan.obj", "not the template's topology"))


@case("masks --retopo missing")
def _(w, s):
    return Case(w.masks_args(s / "L", retopo=s / "none.obj"), 2, ("subject 1", "none.obj", "not found"))


@case("masks --scan an empty file")
def _(w, s):
    return Case(w.masks_args(s / "L", scan=_file(s / "in" / "empty.obj", "")), 2, ("subject 1", "empty.obj"))


# ---- align: arguments and cheap inputs (nothing rendered)
@case("align two scans of one name")
def _(w, s):
    a, b = _file(s / "a" / "x.obj", TRIANGLE), _file(s / "b" / "x.obj", TRIANGLE)
    return Case(w.align(s / "out", [a, b]), 2, ("--scan", "the same name 'x'"))


@case("align --out the scan's folder")
def _(w, s):
    return Case(w.align(w.inputs, [w.scan]), 2, ("--out contains the input",))


@case("align --out an existing file")
def _(w, s):
    return Case(w.align(_file(s / "afile"), [w.scan]), 2, ("--out exists and is a file",))


@case("align --calibration a folder")
def _(w, s):
    (s / "cal").mkdir()
    return Case(w.align(s / "out", [w.scan], "--calibration", str(s / "cal")), 2, ("cal", "is a folder"))


@case("align batch: a scan named ...obj and an untextured scan")
def _(w, s):
    bad, flat = _file(s / "in" / "...obj", TRIANGLE), _file(s / "in" / "flat.obj", TRIANGLE)
    return Case(w.align(s / "out", [bad, flat]), 1, ("...obj", "names a folder"), failed_lines=2)


@case("align batch: --init-landmarks missing for a subject")
def _(w, s):
    a, b = _file(s / "in" / "a.obj", TRIANGLE), _file(s / "in" / "b.obj", TRIANGLE)
    return Case(w.align(s / "out", [a, b], "--init-landmarks", str(s / "in" / "{subject}.txt")), 1, (),
                failed_lines=2)


@case("align --calibration not a mapping")
def _(w, s):
    import importlib.util

    if importlib.util.find_spec("mediapipe") is None:
        pytest.skip("needs mediapipe (the mapping is checked against its point count)")
    cal = _file(s / "cal.txt", "abc\n")
    return Case(w.align(s / "out", [w.scan], "--calibration", str(cal)), 2, ("cal.txt", "calibration mapping"))


# ---- more inputs that must not reach the expensive part
@case("wrap a scan a million times too large")
def _(w, s):
    from realy_build.core.obj import read_obj, write_obj

    mesh = read_obj(w.scan)
    (s / "in").mkdir()
    write_obj(s / "in" / "huge.obj", mesh.copy(mesh.vertices * 1e6))
    return Case(w.wrap(s / "out", "--subject", "1", scan=s / "in" / "huge.obj"), 2,
                ("keypoints.obj", "scan landmarks lie within", "--mm-per-unit"))


@case("masks --template-masks with a broken masks.json")
def _(w, s):
    shutil.copytree(w.masks, s / "tm")
    (s / "tm" / "masks.json").write_text("{")
    argv = w.masks_args(s / "L")
    argv[argv.index("--template-masks") + 1] = str(s / "tm")
    return Case(argv, 2, ("masks.json",))


@case("synth --template-keypoints not keypoints")
def _(w, s):
    return Case(w.synth(s / "b", "--template-keypoints", str(_file(s / "kp.txt", "a b c d\n"))), 2, ("kp.txt",))


# ---- demo: its arguments are checked before anything runs
for _flag, _value in (("-n", "0"), ("--workers", "0"), ("--density", "99"), ("--seed", "-1"), ("--workers", "x")):
    case(f"demo {_flag} {_value}")(
        lambda w, s, f=_flag, v=_value: Case(["demo", "--out", str(s / "d"), f, v, "--no-pipeline"], 2,
                                             ("must be", "--help")))


@case("demo --out an existing file")
def _(w, s):
    return Case(["demo", "--realy-data", str(REALY_DATA), "--out", str(_file(s / "afile")), "--no-pipeline"], 2,
                ("--out exists and is a file",))


@case("demo --out the file system root")
def _(w, s):
    return Case(["demo", "--realy-data", str(REALY_DATA), "--out", "/", "--no-pipeline"], 2,
                ("root of the file system",))


COMMANDS = ("synth", "wrap", "masks", "align", "demo")


def test_the_corpus_is_large_enough():
    per_command = {c: sum(1 for n in CASES if n.split()[0] == c) for c in COMMANDS}
    assert sum(per_command.values()) == len(CASES) >= 30, per_command
    assert min(per_command.values()) >= 5, per_command


@pytest.mark.parametrize("name", list(CASES))
def test_malformed(name, world, tmp_path, monkeypatch):
    monkeypatch.setenv("REALY_LOG_DIR", str(tmp_path / "logs"))
    scratch = tmp_path / "scratch"
    scratch.mkdir()
    c = CASES[name](world, scratch)
    prog = f"realy-build {c.argv[0]}"
    inputs_before, scratch_before = tree_digest(world.inputs), tree_digest(scratch)
    res = run_build(c.argv)
    assert res.code == c.code, res.err
    assert "Traceback" not in res.err and "Traceback" not in res.out
    if c.failed_lines:
        failed = [ln for ln in res.lines(prog) if "FAILED" in ln]
        assert len(failed) == c.failed_lines, res.err
        assert all(ln.count("\n") == 0 for ln in failed)
        assert c.words == () or all(w in failed[0] for w in c.words), failed
        assert "0 of" in res.out and "aligned; failed:" in res.out
    else:
        lines = res.lines(prog)
        assert len(lines) == 1, res.err
        assert lines[0].startswith(f"{prog}: error: "), lines
        assert all(w in lines[0] for w in c.words), (c.words, lines[0])
    assert tree_digest(world.inputs) == inputs_before  # inputs byte-identical
    assert tree_digest(scratch) == scratch_before  # nothing written: no output, no staging, no folder made
    assert not (tmp_path / "logs").exists()  # and no unexpected failure


# ------------------------------------------------------------------ what the corpus cannot show

def _needs(module: str) -> None:
    import importlib.util

    if importlib.util.find_spec(module) is None:
        pytest.skip(f"needs {module}")


def test_align_batch_goes_on_past_bad_subjects(world, menpo_dir, tmp_path):
    """Three scans: one whose file name is '..', one without texture, james: the first two fail
    with one line each, james is aligned into OUT/james/, nothing else is written."""
    _needs("bpy")
    _needs("mediapipe")
    src = tmp_path / "in"
    src.mkdir()
    for f in ("james.obj", "james.obj.mtl", "james.jpg", "james.ljson"):
        shutil.copyfile(menpo_dir / f, src / f)
    bad, flat = _file(src / "...obj", TRIANGLE), _file(src / "flat.obj", TRIANGLE)
    before = tree_digest(src)
    out = tmp_path / "out"
    res = run_build(["align", "--scan", str(bad), str(flat), str(src / "james.obj"), *world.menpo, "--out", str(out),
                     "--init-landmarks", str(src / "james.ljson"), "--quiet"])
    assert res.code == 1, res.err
    failed = [ln for ln in res.lines("realy-build align") if "FAILED" in ln]
    assert len(failed) == 2 and "...obj" in failed[0] and "names a folder" in failed[0], res.err
    assert "subject flat" in failed[1] and "no texture" in failed[1]
    assert "2 of 3 aligned" not in res.out and "1 of 3 aligned; failed: '..', flat" in res.out
    assert sorted(p.name for p in out.iterdir()) == ["james"]
    doc = json.loads((out / "james" / "alignment.json").read_text())
    assert doc["converged"] and doc["subject"] == "james"
    assert not [p for p in (out / "james").iterdir() if p.name.startswith(".")]
    assert tree_digest(src) == before


def test_an_unexpected_failure_is_one_line_with_a_log(world, tmp_path, monkeypatch):
    """The last line of defence: a bug inside the masks stage -> one line naming the subject and
    the scan, the log file holding the traceback, exit 1, nothing written."""
    import realy_build.masks as masks

    def boom(*args, **kwargs):
        raise ZeroDivisionError("a bug")

    monkeypatch.setattr(masks, "transfer", boom)
    monkeypatch.setenv("REALY_LOG_DIR", str(tmp_path / "logs"))
    res = run_build(world.masks_args(tmp_path / "L", "s1"))
    assert res.code == 1
    (line,) = res.lines("realy-build masks")
    assert line.startswith("realy-build masks: error: subject s1: ") and str(world.scan) in line
    assert "unexpected failure (ZeroDivisionError: a bug); the traceback is in " in line
    log = Path(line.rsplit(" ", 1)[1])
    assert log.parent == tmp_path / "logs" and "Traceback" in log.read_text() and "boom" in log.read_text()
    assert not (tmp_path / "L").exists()


def test_an_unexpected_failure_in_align_fails_that_subject_only(world, tmp_path, monkeypatch):
    import realy_build.align as align
    import realy_build.landmarks as landmarks

    class Detector:
        name, n_points = "mediapipe", 478

        def close(self):
            pass

    def run(scan_path, *args, **kwargs):
        if Path(scan_path).stem == "a":
            raise KeyError("a bug")
        raise align.AlignmentError("no face found", scan_path, "b")

    monkeypatch.setattr(landmarks, "get_detector", lambda name: Detector())
    monkeypatch.setattr(align, "run", run)
    monkeypatch.setenv("REALY_LOG_DIR", str(tmp_path / "logs"))
    a, b = _file(tmp_path / "in" / "a.obj", TRIANGLE), _file(tmp_path / "in" / "b.obj", TRIANGLE)
    res = run_build(world.align(tmp_path / "out", [a, b]))
    assert res.code == 1
    failed = [ln for ln in res.lines("realy-build align") if "FAILED" in ln]
    assert len(failed) == 2
    assert "subject a: " in failed[0] and "unexpected failure (KeyError: 'a bug'); the traceback is in" in failed[0]
    assert "subject b" in failed[1] and "no face found" in failed[1]
    assert "0 of 2 aligned; failed: a, b" in res.out
    assert len(list((tmp_path / "logs").iterdir())) == 1


def test_wrap_outputs_appear_only_when_complete(tmp_path):
    """retopo.obj and wrap_report.json are staged: a failure while writing them (here the report
    cannot be serialised) leaves the output folder as it was."""
    from realy_build.core.mesh import Mesh
    from realy_build.wrap import WrapResult, write_wrap_outputs

    out = tmp_path / "w"
    _file(out / "notes.txt", "mine\n")
    mesh = Mesh(np.eye(3), np.array([[0, 1, 2]]))
    before = tree_digest(out)
    with pytest.raises(TypeError):
        write_wrap_outputs(WrapResult(mesh, {"bad": object()}), out)
    assert tree_digest(out) == before
    write_wrap_outputs(WrapResult(mesh, {"subject": "x"}), out)
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt", "retopo.obj", "wrap_report.json"]


def test_synth_replaces_only_its_own_benchmark(world, tmp_path):
    """A failure part-way leaves an earlier benchmark as it was; a successful rerun replaces the
    benchmark's own entries and leaves the user's other files alone."""
    from realy_build.data import load_template_inputs
    from realy_build.synth import SynthOptions, generate_benchmark

    inputs = load_template_inputs("hifi3d", None, REALY_DATA, world.masks)
    root = tmp_path / "bench"
    assert run_build(world.synth(root)).code == 0
    _file(root / "eval" / "REALY_error.txt", "mine\n")
    before = tree_digest(root)

    def fail(stage, truths):
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError):
        generate_benchmark(inputs.mesh, inputs.keypoint_def, inputs.masks, root, 1, 9, SynthOptions(density=1),
                           extra_outputs=fail)
    assert tree_digest(root) == before
    generate_benchmark(inputs.mesh, inputs.keypoint_def, inputs.masks, root, 1, 9, SynthOptions(density=1))
    after = tree_digest(root)
    assert after["eval/REALY_error.txt"] == before["eval/REALY_error.txt"]
    assert after["ground_truth/1/scan.obj"] != before["ground_truth/1/scan.obj"]  # another seed
    assert "template_masks" in after  # the CLI's own entries of the earlier run, not generate_benchmark's
    assert not [k for k in after if ".partial-" in k or ".old-" in k]
    assert (root / ".realy-output").read_text() == "realy-build synth\n"


def test_masks_rerun_replaces_its_own_subject_only(world, tmp_path):
    """A second run for the same subject replaces what the first wrote (its marker says so); the
    layout is what REALY ships plus that hidden marker."""
    out = tmp_path / "L"
    assert run_build(world.masks_args(out, "1")).code == 0
    region = out / "REALY_scan_region" / "1"
    names = sorted(p.name for p in region.iterdir())
    assert names == sorted([".realy-output", "transfer.json"] + [f"{r}{x}" for r in ("nose", "mouth", "forehead",
                                                                                       "cheek")
                                                               for x in (".obj", "_vertices.txt", "_faces.txt")])
    first = tree_digest(out)
    assert run_build(world.masks_args(out, "1")).code == 0
    second = tree_digest(out)
    assert {k: v for k, v in second.items() if not k.endswith("transfer.json")} == \
        {k: v for k, v in first.items() if not k.endswith("transfer.json")}


def test_the_reference_data_is_untouched(anchors_before):
    files = list(anchors_before)
    assert {f: hashlib.sha256(Path(f).read_bytes()).hexdigest() for f in files} == anchors_before
