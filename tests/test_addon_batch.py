"""``blender_addon/batch.py``: the add-on's keypoint and mask conversions for a folder of meshes,
headless, run as users run it: with the bpy wheel (``python batch.py COMMAND ...``) and in Debian's
Blender 3.4 (``blender -b --factory-startup -P batch.py -- COMMAND ...``; skipped without it).

On REALY's templates (../shared/anchors/realy_data): barycentric -> vertex indices -> barycentric
keeps each keypoint's corner of largest weight; x y z output equals the barycentric evaluation in
float64 within 1e-5 (Blender keeps float32 vertices); a masks folder -> .blend -> masks folder gives
the same index sets and the keypoints back exactly; a bad mesh and a wrong-count keypoint file fail
alone (one line each), the rest is written, exit 1. Inputs are never modified, nothing half-written
is left, no traceback reaches the user. bpy is imported only in the subprocesses.
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import os
import re
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from realy_build.core.keypoints import read_barycentric, read_keypoint_definition
from realy_build.core.layout import CAVITIES, REGIONS
from realy_build.core.maskfiles import TemplateMasks, load_template_masks, save_template_masks
from realy_build.core.obj import read_obj

ROOT = Path(__file__).resolve().parents[1]
BATCH = ROOT / "blender_addon" / "batch.py"
REALY_DATA = ROOT.parent / "shared" / "anchors" / "realy_data"
TEMPLATES = ("HIFI3D", "BFM09", "FLAME")
RUNNERS = ("wheel", "blender34")
#: x y z output against the float64 evaluation of the barycentric file (Blender stores float32)
XYZ_TOLERANCE = 1e-5
#: the timings of this file's batch runs, printed with pytest -s
TIMES: dict[str, float] = {}


def template(name: str) -> tuple[Path, Path]:
    obj, txt = REALY_DATA / f"{name}.obj", REALY_DATA / f"{name}.txt"
    if not obj.is_file() or not txt.is_file():
        pytest.skip(f"reference data not found at {REALY_DATA} ({name})")
    return obj, txt


def launcher(runner: str) -> list[str]:
    if runner == "wheel":
        if importlib.util.find_spec("bpy") is None:
            pytest.skip("the bpy wheel is not installed in this Python")
        return [sys.executable, str(BATCH)]
    blender = shutil.which("blender")
    if blender is None:
        pytest.skip("no blender binary on PATH (Debian's Blender 3.4)")
    return [blender, "-b", "--factory-startup", "-P", str(BATCH), "--"]


@dataclass
class Result:
    code: int
    out: list[str]  # the batch's own lines on standard output (Blender prints its banner there too)
    err: list[str]  # the batch's lines on standard error
    stderr: str


def run_batch(runner: str, tmp_path: Path, *args, label: str | None = None) -> Result:
    """The batch run in ``tmp_path`` (paths under it given relative, as its messages then show them)."""
    logs = tmp_path / "crash-logs"
    env = {**os.environ, "REALY_LOG_DIR": str(logs)}
    args = [os.path.relpath(a, tmp_path) if isinstance(a, Path) and tmp_path in a.parents else str(a) for a in args]
    t0 = time.perf_counter()
    res = subprocess.run([*launcher(runner), *args], capture_output=True, text=True, timeout=300,
                         env=env, cwd=tmp_path)
    TIMES[f"{runner}: {label or args[0]}"] = time.perf_counter() - t0
    for text in (res.stdout, res.stderr):
        assert "Traceback" not in text, text
    assert not logs.exists(), f"an unexpected failure wrote a crash log: {list(logs.iterdir())}"
    return Result(res.returncode, [ln for ln in res.stdout.splitlines() if ln.startswith("batch.py")],
                  [ln for ln in res.stderr.splitlines() if ln.startswith("batch.py")], res.stderr)


def snapshot(*folders: Path) -> dict[str, tuple[str, int]]:
    """Every file under the folders (links followed): content hash and modification time."""
    out = {}
    for folder in folders:
        for p in sorted(folder.rglob("*")):
            if p.is_file():
                out[str(p)] = (hashlib.sha256(p.read_bytes()).hexdigest(), p.stat().st_mtime_ns)
    return out


def linked(folder: Path, files: list[Path], names: list[str] | None = None) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for i, f in enumerate(files):
        (folder / (names[i] if names else f.name)).symlink_to(f)
    return folder


def all_names(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


def corners(obj: Path, txt: Path) -> tuple[np.ndarray, object, object]:
    """The vertex of each keypoint's corner of largest weight, the mesh, and the keypoints."""
    mesh = read_obj(obj)
    kp = read_keypoint_definition(txt, mesh.faces)
    return mesh.faces[kp.triangles, kp.weights.argmax(axis=1)], mesh, kp


@pytest.fixture(scope="module", autouse=True)
def report_times():
    yield
    for name, seconds in TIMES.items():
        print(f"  {name}: {seconds:.2f} s")


@pytest.mark.parametrize("runner", RUNNERS)
def test_barycentric_to_indices_and_back_keeps_the_corners_and_xyz_is_the_evaluation(runner, tmp_path):
    files = {t: template(t) for t in TEMPLATES}
    meshes = linked(tmp_path / "meshes", [f[0] for f in files.values()])
    bary = linked(tmp_path / "barycentric", [f[1] for f in files.values()])
    before = snapshot(meshes, bary)

    r1 = run_batch(runner, tmp_path, "keypoints", "--meshes", meshes, "--keypoints", bary, "--format", "INDICES",
                   "--out", tmp_path / "indices", label="keypoints -> INDICES (3 templates)")
    assert r1.code == 0, r1.stderr
    assert r1.out[-1] == "batch.py: 3 done, 0 failed"
    assert [ln.split(":")[1].strip() for ln in r1.out[:-1]] == ["[1/3] BFM09", "[2/3] FLAME", "[3/3] HIFI3D"]
    # HIFI3D's keypoints sit on vertices already; BFM09's and FLAME's are inside triangles
    assert r1.err == [f"batch.py: {t}: warning: 85 of 85 keypoints were not on a vertex: saved the corner of "
                      "largest weight" for t in ("BFM09", "FLAME")]
    r2 = run_batch(runner, tmp_path, "keypoints", "--meshes", meshes, "--keypoints", tmp_path / "indices",
                   "--format", "BARYCENTRIC", "--out", tmp_path / "back", "--quiet",
                   label="keypoints INDICES -> BARYCENTRIC")
    assert r2.code == 0, r2.stderr
    assert r2.out == ["batch.py: 3 done, 0 failed"] and r2.err == []  # --quiet: the summary only
    r3 = run_batch(runner, tmp_path, "keypoints", "--meshes", meshes, "--keypoints", bary, "--format", "xyz",
                   "--out", tmp_path / "xyz", label="keypoints -> XYZ")
    assert r3.code == 0, r3.stderr

    for name, (obj, txt) in files.items():
        corner, mesh, kp = corners(obj, txt)
        indices = np.array((tmp_path / "indices" / f"{name}.txt").read_text().split(), dtype=np.int64)
        np.testing.assert_array_equal(indices, corner)
        back = read_barycentric(tmp_path / "back" / f"{name}.txt", n_faces=len(mesh.faces))
        np.testing.assert_array_equal(mesh.faces[back.triangles, back.weights.argmax(axis=1)], corner)
        assert (back.weights.max(axis=1) == 1.0).all()  # on the vertex exactly
        xyz = np.loadtxt(tmp_path / "xyz" / f"{name}.txt")
        err = np.abs(xyz - kp.evaluate(mesh.vertices, mesh.faces)).max()
        assert xyz.shape == (85, 3) and err < XYZ_TOLERANCE, (name, err)  # measured 3.2e-7 to 5.0e-7
    for out in ("indices", "back", "xyz"):
        assert all_names(tmp_path / out) == ["BFM09.txt", "FLAME.txt", "HIFI3D.txt"]  # no temporary file left
    assert snapshot(meshes, bary) == before


def simple_masks(n: int, seed: int) -> TemplateMasks:
    """Index sets of a template with ``n`` vertices: ranges, a strided set, a cavity, an empty one."""
    rng = np.random.default_rng(seed)
    regions = {"nose": np.arange(0, n // 10), "mouth": np.arange(n // 10, n // 5),
               "forehead": np.sort(rng.choice(np.arange(n // 5, n // 2), n // 20, replace=False)),
               "cheek": np.arange(n // 2, n, 7)}
    cavities = {"eyeballs": np.arange(n // 5 - 30, n // 5), "nostrils": np.zeros(0, dtype=np.int64)}
    return TemplateMasks(regions, cavities, n_vertices=n)


@pytest.mark.parametrize("runner", RUNNERS)
def test_masks_folder_to_blend_and_back_gives_the_same_sets_and_keypoints(runner, tmp_path):
    names = ("HIFI3D", "FLAME")
    files = {t: template(t) for t in names}
    meshes = linked(tmp_path / "meshes", [f[0] for f in files.values()])
    bary = linked(tmp_path / "barycentric", [f[1] for f in files.values()])
    sizes = {}
    for i, name in enumerate(names):
        n = len(read_obj(files[name][0]).vertices)
        sizes[name] = n
        save_template_masks(simple_masks(n, i), tmp_path / "masks" / name)  # a masks folder per mesh
    before = snapshot(meshes, bary, tmp_path / "masks")

    r1 = run_batch(runner, tmp_path, "masks-to-blend", "--meshes", meshes, "--masks", tmp_path / "masks",
                   "--keypoints", bary, "--out", tmp_path / "blends", label="masks-to-blend (2 templates)")
    assert r1.code == 0, r1.stderr
    assert r1.out[-1] == "batch.py: 2 done, 0 failed"
    assert "85 keypoints from FLAME.txt -> blends/FLAME.blend" in r1.out[0]
    # the cavity sets overlap no region except the band of 30 vertices given to 'eyeballs' from 'mouth'
    assert r1.err == [f"batch.py: {t}: warning: masks/{t}: region 'mouth' holds 30 vertices of the cavity set "
                      "'eyeballs'" for t in ("FLAME", "HIFI3D")]
    assert all_names(tmp_path / "blends") == ["FLAME.blend", "HIFI3D.blend"]
    blend_bytes = (tmp_path / "blends" / "FLAME.blend").read_bytes()
    assert blend_bytes.startswith(b"BLENDER")

    r2 = run_batch(runner, tmp_path, "blend-to-masks", "--blends", tmp_path / "blends", "--out", tmp_path / "back",
                   label="blend-to-masks (2 files)")
    assert r2.code == 0, r2.stderr
    assert r2.out[-1] == "batch.py: 2 done, 0 failed"
    assert all_names(tmp_path / "back") == ["FLAME", "HIFI3D"]
    for i, name in enumerate(names):
        want = simple_masks(sizes[name], i)
        got = load_template_masks(tmp_path / "back" / name, n_vertices=sizes[name])
        assert set(got.regions) == set(REGIONS) and set(got.cavities) == {"eyeballs", "nostrils"} <= set(CAVITIES)
        for kind in ("regions", "cavities"):
            for key, idx in getattr(want, kind).items():
                np.testing.assert_array_equal(getattr(got, kind)[key], idx)
        assert json.loads((tmp_path / "back" / name / "masks.json").read_text())["n_vertices"] == sizes[name]
        orig = read_barycentric(files[name][1])
        kp = read_barycentric(tmp_path / "back" / name / "keypoints.txt")
        np.testing.assert_array_equal(kp.triangles, orig.triangles)
        np.testing.assert_array_equal(kp.weights, orig.weights)  # doubles kept exactly through the .blend

    # a second run leaves the (perhaps painted) .blend files alone without --overwrite
    r3 = run_batch(runner, tmp_path, "masks-to-blend", "--meshes", meshes, "--masks", tmp_path / "masks",
                   "--out", tmp_path / "blends", "-q", label="masks-to-blend again (refused)")
    assert r3.code == 1
    assert r3.err == [f"batch.py: {t}: blends/{t}.blend: exists (perhaps painted already): it is left alone; remove "
                      "it, choose another --out, or give --overwrite" for t in ("FLAME", "HIFI3D")]
    assert r3.out == ["batch.py: 0 done, 2 failed: FLAME, HIFI3D"]
    assert (tmp_path / "blends" / "FLAME.blend").read_bytes() == blend_bytes
    assert snapshot(meshes, bary, tmp_path / "masks") == before


@pytest.mark.parametrize("runner", RUNNERS)
def test_a_broken_mesh_and_a_wrong_count_keypoint_file_fail_alone(runner, tmp_path):
    obj, txt = template("FLAME")
    meshes = linked(tmp_path / "meshes", [obj, obj], ["good.obj", "short.obj"])
    (meshes / "broken.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n")
    kps = tmp_path / "keypoints"
    kps.mkdir()
    rows = json.loads(txt.read_text())
    (kps / "good.txt").write_text(txt.read_text())
    (kps / "broken.txt").write_text(txt.read_text())
    (kps / "short.txt").write_text(json.dumps(rows[:10]))
    before = snapshot(meshes, kps)

    r = run_batch(runner, tmp_path, "keypoints", "--meshes", meshes, "--keypoints", kps, "--format", "XYZ",
                  "--out", tmp_path / "out", label="keypoints, 2 of 3 bad")
    assert r.code == 1
    assert r.err == ["batch.py: broken: meshes/broken.obj: line 4: a face references vertex 9 but the file has 3 "
                     "vertices",
                     "batch.py: short: keypoints/short.txt: wrong keypoint count: 10 (expected 85, or 68 for iBUG-68)"]
    assert r.out == ["batch.py: [2/3] good: 85 keypoints from good.txt -> out/good.txt (XYZ)",
                     "batch.py: 1 done, 2 failed: broken, short"]
    assert all_names(tmp_path / "out") == ["good.txt"]  # nothing for the failed ones, no temporary file
    _corner, mesh, kp = corners(obj, txt)
    xyz = np.loadtxt(tmp_path / "out" / "good.txt")
    assert np.abs(xyz - kp.evaluate(mesh.vertices, mesh.faces)).max() < XYZ_TOLERANCE
    assert snapshot(meshes, kps) == before


def test_unusable_arguments_exit_2_in_one_line_and_help_explains_each_command(tmp_path):
    helps = run_batch("wheel", tmp_path, "--help")
    assert helps.code == 0
    r = subprocess.run([*launcher("wheel"), "keypoints", "--help"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "INDICES" in r.stdout and "<stem>.<ext>" in r.stdout
    obj, txt = template("FLAME")
    meshes = linked(tmp_path / "meshes", [obj])
    missing = run_batch("wheel", tmp_path, "keypoints", "--meshes", meshes, "--keypoints", txt, "--format", "XYZ",
                        label="missing --out")
    assert missing.code == 2
    assert missing.err == ["batch.py keypoints: error: the following arguments are required: --out (see batch.py "
                           "keypoints --help)"]
    into_input = run_batch("wheel", tmp_path, "keypoints", "--meshes", meshes, "--keypoints", meshes, "--format",
                           "XYZ", "--out", meshes, label="--out is an input")
    assert into_input.code == 2
    assert len(into_input.err) == 1 and "writing there could replace or delete it" in into_input.err[0]
    assert all_names(meshes) == ["FLAME.obj"]


def test_blender_34_names_a_blend_saved_by_a_newer_blender(tmp_path):
    """A .blend of the wheel (Blender 5.0) cannot be read by Blender 3.4: one line that says why."""
    launcher("blender34")
    obj, _txt = template("FLAME")
    meshes = linked(tmp_path / "meshes", [obj])
    save_template_masks(simple_masks(len(read_obj(obj).vertices), 0), tmp_path / "masks")  # one folder for all
    made = run_batch("wheel", tmp_path, "masks-to-blend", "--meshes", meshes, "--masks", tmp_path / "masks",
                     "--out", tmp_path / "blends", "-q", label="masks-to-blend (FLAME)")
    assert made.code == 0, made.stderr
    r = run_batch("blender34", tmp_path, "blend-to-masks", "--blends", tmp_path / "blends", "--out", tmp_path / "back",
                  label="blend-to-masks of a 5.0 file")
    if r.code == 0:
        pytest.skip("the blender on PATH reads Blender 5.0 files (not Debian's 3.4)")
    assert r.code == 1
    assert len(r.err) == 1 and r.err[0].startswith("batch.py: FLAME: blends/FLAME.blend: cannot open: ")
    assert re.search(r"\(saved by Blender 5\.0, newer than this Blender [34]\.\d+: run the batch with that one\)$",
                     r.err[0]), r.err[0]
    assert r.out[-1] == "batch.py: 0 done, 1 failed: FLAME"
    assert not (tmp_path / "back").exists()
