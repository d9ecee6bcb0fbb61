"""The refinement round trip (issue 25, "Tell the builder what to check"): build, check by hand in
the add-on, rebuild.

Two synthetic raw scans (``realy-build synth``, density 1) are built into a benchmark with
``realy-build run --stages align,wrap,masks`` and a mean-face prediction (HIFI3D itself) is
evaluated with ``realy-eval``. Then, in this process under the bpy wheel, the add-on imports built
subject 1 (``realy.import_built_subject``: its aligned scan, the published keypoints and the wrap's
keypoints to check), moves the mouth corners 48 and 54 by 1 mm along the surface as the pick tool's
drag does (the list's active slot, a view ray cast onto the surface, ``pick.place``) and saves the
refinement (``realy.save_refinement``: ``refined/1.obj``). The same ``realy-build run`` again must
run exactly one task, subject 1's masks stage (every other stamp unchanged), publish the refined
points as ``REALY_HIFI3D_keypoints/1.obj`` (subject 2's file byte-identical) and say so in its
``transfer.json``; ``realy-eval`` again changes subject 1's errors only.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
REALY_DATA = ROOT.parent / "shared" / "anchors" / "realy_data"
ADDON_PARENT = ROOT / "blender_addon"
ADDON = "realy_blender"
SUBJECTS = ("1", "2")
REGIONS = ("nose", "mouth", "forehead", "cheek")
#: the keypoints moved by hand (the mouth corners) and by how much (mm, along the surface)
MOVED = (48, 54)
MOVE_MM = 1.0

pytestmark = pytest.mark.slow


def _need():
    if not (REALY_DATA / "HIFI3D.obj").is_file() or not (REALY_DATA / "HIFI3D.txt").is_file():
        pytest.skip(f"reference data not found at {REALY_DATA}")  # a failure under REALY_REQUIRE_DATA=1
    for mod in ("bpy", "mediapipe", "distributed"):
        pytest.importorskip(mod)


def _run(*args: str, timeout: float = 900) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *args], cwd=str(ROOT), capture_output=True, text=True, timeout=timeout)


def _build(*args: str) -> subprocess.CompletedProcess:
    return _run("-m", "realy_build.cli", *args)


def _eval(bench: Path, predictions: Path, save: Path) -> dict[str, dict[str, float]]:
    """``realy-eval`` (its entry point, realy_build.cli:realy_eval) on the benchmark: errors per subject."""
    r = _run("-c", "import sys; from realy_build.cli import realy_eval; sys.exit(realy_eval())",
             "--REALY_HIFI3D_keypoints", str(bench / "REALY_HIFI3D_keypoints"),
             "--REALY_scan_region", str(bench / "REALY_scan_region"), "--scale_path", str(bench / "metrical_scale.txt"),
             "--prediction", str(predictions), "--template_dir", str(REALY_DATA), "--save", str(save),
             "--no_plots", "--no_error_maps", "--quiet")
    assert r.returncode == 0, r.stdout + r.stderr
    doc = json.loads((save / "results.json").read_text())
    assert sorted(s["subject"] for s in doc["subjects"]) == list(SUBJECTS)
    assert all(s["status"] == "ok" for s in doc["subjects"]), doc["subjects"]
    return {s["subject"]: s["errors_mm"] for s in doc["subjects"]}


def _tasks_run(r: subprocess.CompletedProcess) -> int:
    m = re.search(r"realy-build run: (\d+) of (\d+) built; (\d+) task\(s\) run", r.stdout)
    assert m, r.stdout + r.stderr
    assert m.group(1) == m.group(2) == str(len(SUBJECTS)), r.stdout
    return int(m.group(3))


def _stamps(bench: Path) -> dict[tuple[str, str], bytes]:
    return {(sid, stage): (bench / "work" / sid / stage / "stamp.json").read_bytes()
            for sid in SUBJECTS for stage in ("align", "wrap", "masks")}


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """The raw scans, their units, the benchmark built from them and the mean-face evaluation."""
    _need()
    root = tmp_path_factory.mktemp("refine")
    B = root / "B"
    r = _build("synth", "--template", "hifi3d", "--realy-data", str(REALY_DATA), "--out", str(B), "-n", "2",
               "--density", "1", "--seed", "0", "--quiet")
    assert r.returncode == 0, r.stderr
    scans, pred = root / "scans", root / "pred"
    scans.mkdir()
    pred.mkdir()
    lines = []
    for sid in SUBJECTS:
        shutil.copy(B / "ground_truth" / sid / "scan_raw.obj", scans / f"{sid}.obj")
        t = json.loads((B / "ground_truth" / sid / "transform.json").read_text())
        lines.append(f"{sid} {t['mm_per_unit'] / t['s']!r}")
        shutil.copy(REALY_DATA / "HIFI3D.obj", pred / f"{sid}.obj")  # a mean-face method
    units = root / "units.txt"
    units.write_text("\n".join(lines) + "\n")
    bench = root / "bench"
    args = ("run", "--scans", str(scans), "--realy-data", str(REALY_DATA), "--out", str(bench), "--shaded",
            "--scan-unit-mm", str(units), "--stages", "align,wrap,masks", "--workers", "2", "--quiet")
    r = _build(*args)
    assert r.returncode == 0, r.stdout + r.stderr
    assert _tasks_run(r) == 3 * len(SUBJECTS)
    return {"root": root, "bench": bench, "args": args, "pred": pred, "errors": _eval(bench, pred, root / "eval1")}


@pytest.fixture
def addon():
    """The add-on enabled in this process (bpy wheel) on an empty scene; left as it was found."""
    bpy = pytest.importorskip("bpy")
    import addon_utils

    if str(ADDON_PARENT) not in sys.path:
        sys.path.append(str(ADDON_PARENT))
    was = ADDON in bpy.context.preferences.addons
    mod = addon_utils.enable(ADDON, default_set=True, handle_error=None)
    assert mod is not None, "the add-on did not enable"
    bpy.ops.wm.read_homefile(use_empty=True)
    yield bpy
    bpy.ops.wm.read_homefile(use_empty=True)
    if not was:
        addon_utils.disable(ADDON, default_set=True)


def _move_along_surface(obj, slot: int, away_from: int, units: float) -> float:
    """Move keypoint ``slot`` by ``units`` along the surface, away from keypoint ``away_from``, as the
    pick tool's drag does: the slot made active in the list, a view ray (straight down the surface
    normal onto the target) cast through the tool's own BVH, the hit placed in the active slot.
    Returns the distance moved (units)."""
    from realy_blender import meshdata, pick

    obj.realy.active_slot = slot
    tri, _w, xyz = meshdata.keypoints_of(obj)
    V, T = meshdata.vertices_of(obj), meshdata.triangles_of(obj)
    a, b, c = V[T[tri[slot]]]
    n = np.cross(b - a, c - a)
    n /= np.linalg.norm(n)
    n *= np.sign(n @ (xyz[slot] - V.mean(axis=0)))  # outwards: where a view of the face looks from
    d = xyz[slot] - xyz[away_from]
    d -= (d @ n) * n  # in the tangent plane
    target = xyz[slot] + units * d / np.linalg.norm(d)
    hit = pick.cast(obj, target + 5.0 * units * n, -n)
    assert hit is not None
    pick.place(obj, obj.realy.active_slot, *hit)
    pick.push_undo("Move keypoint")
    return float(np.linalg.norm(meshdata.keypoints_of(obj)[2][slot] - xyz[slot]))


def test_a_refinement_saved_in_the_addon_is_published_by_the_next_run(built, addon, capfd):
    bpy = addon
    from realy_blender import built_ops, meshdata
    from realy_blender.realy_build.core.keypoints import read_points

    from realy_build import pipeline_tasks

    # the add-on writes where the pipeline reads
    assert built_ops.REFINED_DIR == pipeline_tasks.REFINED_DIR and built_ops.UNCERTAINTY[1] == \
        pipeline_tasks.UNCERTAINTY_FILE
    bench = built["bench"]
    published = {sid: (bench / "REALY_HIFI3D_keypoints" / f"{sid}.obj").read_bytes() for sid in SUBJECTS}
    stamps = _stamps(bench)
    unc = json.loads((bench / "work" / "1" / "wrap" / "keypoint_uncertainty.json").read_text())

    # the add-on: import built subject 1, move the mouth corners by 1 mm, save the refinement
    assert bpy.ops.realy.import_built_subject(directory=str(bench), subject="1") == {"FINISHED"}
    obj = bpy.context.view_layer.objects.active
    assert obj["realy_subject"] == "1" and len(obj.realy.slots) == 85 and all(s.placed for s in obj.realy.slots)
    before = meshdata.keypoints_of(obj)[2].copy()
    assert np.array_equal(before, read_points(bench / "REALY_HIFI3D_keypoints" / "1.obj"))
    assert [k for k, s in enumerate(obj.realy.slots) if s.check] == sorted(unc["check"])
    assert list(meshdata.check_slots(obj)) == unc["check"]
    assert np.abs(np.array([s.uncertainty_mm for s in obj.realy.slots]) - unc["uncertainty_mm"]).max() < 1e-6
    mm = json.loads((bench / "work" / "1" / "align" / "alignment.json").read_text())["mm_per_unit"]
    for slot, other in (MOVED, MOVED[::-1]):
        moved_mm = _move_along_surface(obj, slot, other, MOVE_MM / mm) * mm
        assert 0.8 * MOVE_MM < moved_mm < 1.2 * MOVE_MM, moved_mm
    after = meshdata.keypoints_of(obj)[2].copy()
    assert list(np.flatnonzero(np.abs(after - before).max(axis=1) > 0)) == list(MOVED)
    capfd.readouterr()
    assert bpy.ops.realy.save_refinement() == {"FINISHED"}
    refined_file = bench / "refined" / "1.obj"
    assert (f"saved 85 keypoints to {refined_file}; run realy-build run again to republish subject 1"
            in capfd.readouterr().out)
    refined = read_points(refined_file)
    assert np.array_equal(refined, after)

    # the same run again: subject 1's masks stage only
    r = _build(*built["args"])
    assert r.returncode == 0, r.stdout + r.stderr
    assert _tasks_run(r) == 1
    now = _stamps(bench)
    assert [key for key in stamps if now[key] != stamps[key]] == [("1", "masks")]
    assert json.loads(now["1", "masks"])["info"]["refined"] is True
    assert (bench / "REALY_HIFI3D_keypoints" / "2.obj").read_bytes() == published["2"]
    republished = read_points(bench / "REALY_HIFI3D_keypoints" / "1.obj")
    assert np.abs(republished - refined).max() <= 5.001e-7  # the published file's 6 decimals
    assert np.abs(republished - before).max() > 0.5 / mm
    transfer = json.loads((bench / "work" / "1" / "masks" / "REALY_scan_region" / "1" / "transfer.json").read_text())
    assert "refined by hand" in transfer["keypoints"], transfer["keypoints"]

    # the evaluation: subject 1's errors change, subject 2's do not
    errors = _eval(bench, built["pred"], built["root"] / "eval2")
    assert errors["2"] == built["errors"]["2"]
    diff = max(abs(errors["1"][r] - built["errors"]["1"][r]) for r in REGIONS)
    assert diff > 1e-6, (errors["1"], built["errors"]["1"])
    assert os.path.isfile(refined_file)  # the refinement stays: the next runs keep publishing it
