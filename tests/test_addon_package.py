"""``realy-build addon``: the installable Blender add-on (realy_build/addon_build.py).

The zips are built once per module through the CLI. Checked: the packed ``realy_build`` modules are
exactly the import closure of the add-on and byte-identical to the sources; they import with scipy,
trimesh and igl blocked; Blender's validator accepts the extension zip; the extension installs and
enables in a throwaway user profile of the bpy wheel and its operators work from there (relative
imports: the suite's own ``realy_build`` is never loaded), and the legacy zip reinstalls it there
(4.2+ takes either zip); the legacy zip installs and works in Debian's Blender 3.4; both zips are
deterministic; unusable ``--out`` folders are refused with one line and nothing written. bpy is
imported only in subprocesses (the pytest worker stays clean).
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
import subprocess
import sys
import textwrap
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest

from realy_build import addon_build
from realy_build.addon_build import ADDON_ID, DEFAULT_SOURCE, PACKAGE_DIR, build_addon, extension_cli, module_closure
from realy_build.cli import main as build_main
from realy_build.core.errors import InputError
from realy_build.core.keypoints import read_barycentric

ROOT = Path(__file__).resolve().parents[1]
ANCHORS = ROOT.parent / "shared" / "anchors"
REALY_DATA = ANCHORS / "realy_data"
MODULE = f"bl_ext.user_default.{ADDON_ID}"
#: the timings of this file's steps, printed at the end (pytest -s) and kept for the report
TIMES: dict[str, float] = {}


def realy_data() -> Path:
    """REALY's HIFI3D template (../shared/anchors); a data skip (a failure with REALY_REQUIRE_DATA=1)."""
    if not (REALY_DATA / "HIFI3D.obj").is_file() or not (REALY_DATA / "HIFI3D.txt").is_file():
        pytest.skip(f"reference data not found at {REALY_DATA}")
    return REALY_DATA


def needs_wheel() -> Path:
    cli = extension_cli()
    if cli is None:
        pytest.skip("the bpy wheel (Blender's extension CLI) is not installed")
    return cli


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> dict:
    """``realy-build addon --out OUT`` once: its result, printed lines and the zips' names."""
    out = tmp_path_factory.mktemp("addon") / "dist"
    stdout, stderr = io.StringIO(), io.StringIO()
    t0 = time.perf_counter()
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        code = build_main(["addon", "--out", str(out)])
    TIMES["build (CLI, build + validate)"] = time.perf_counter() - t0
    assert code == 0, stderr.getvalue()
    version = addon_build.addon_version(DEFAULT_SOURCE)
    ext, legacy = out / f"{ADDON_ID}-{version}.zip", out / f"{ADDON_ID}-{version}-legacy.zip"
    return {"out": out, "ext": ext, "legacy": legacy, "stdout": stdout.getvalue(), "version": version}


def _packed(zip_path: Path, prefix: str) -> dict[str, bytes]:
    with zipfile.ZipFile(zip_path) as zf:
        return {n[len(prefix):]: zf.read(n) for n in zf.namelist() if n.startswith(prefix)}


def test_the_output_folder_holds_the_two_zips_and_the_cli_names_them(built):
    out = built["out"]
    assert sorted(p.name for p in out.iterdir()) == sorted([".realy-output", built["ext"].name, built["legacy"].name])
    lines = built["stdout"].splitlines()
    modules = module_closure()
    assert f"{len(modules)} realy_build modules packed" in lines[0]
    assert str(built["ext"]) in built["stdout"] and str(built["legacy"]) in built["stdout"]
    assert "validated by Blender's extension CLI" in built["stdout"] or extension_cli() is None
    TIMES["zip sizes (extension, legacy) bytes"] = (built["ext"].stat().st_size, built["legacy"].stat().st_size)
    TIMES["packed realy_build modules"] = len(modules)


def test_packed_modules_are_exactly_the_closure_and_byte_identical(built):
    modules = {m.as_posix() for m in module_closure()}
    assert {"__init__.py", "core/__init__.py", "core/errors.py", "core/mesh.py", "core/keypoints.py",
            "core/maskfiles.py", "core/colormap.py", "core/camera.py"} <= modules
    assert not modules & {"template_masks.py", "core/geometry.py", "core/nicp.py", "core/sparse_solve.py",
                          "data.py", "cli.py", "addon_build.py"}
    addon = {f.as_posix() for f in addon_build.addon_files(DEFAULT_SOURCE)}
    assert "__init__.py" in addon and "blender_manifest.toml" in addon and not any("tests" in f for f in addon)
    for zip_path, prefix in ((built["ext"], ""), (built["legacy"], f"{ADDON_ID}/")):
        files = _packed(zip_path, prefix)
        packed = {n[len("realy_build/"):]: data for n, data in files.items() if n.startswith("realy_build/")}
        assert set(packed) == modules, zip_path.name
        assert all(packed[m] == (PACKAGE_DIR / m).read_bytes() for m in modules)
        own = {n: data for n, data in files.items() if not n.startswith("realy_build/")}
        assert set(own) == addon, zip_path.name
        assert all(own[f] == (DEFAULT_SOURCE / f).read_bytes() for f in addon)
    with zipfile.ZipFile(built["legacy"]) as zf:  # one top-level folder, sorted, fixed time stamps
        names = zf.namelist()
        assert names == sorted(names) and {n.split("/")[0] for n in names} == {ADDON_ID}
        assert {i.date_time for i in zf.infolist()} == {addon_build.FIXED_TIME}


BLOCKER = """
import importlib, importlib.abc, json, sys
BLOCKED = {"scipy", "igl", "cholespy", "trimesh", "matplotlib", "bpy"}
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ImportError(f"blocked in this test: {name}")
        return None
sys.meta_path.insert(0, Block())
sys.path.insert(0, sys.argv[1])
files = {}
for name in sys.argv[2:]:
    files[name] = importlib.import_module(name).__file__
leaked = sorted({m.split(".")[0] for m in sys.modules} & BLOCKED)
print(json.dumps({"files": files, "leaked": leaked}))
"""


def test_the_packed_realy_build_imports_with_scipy_trimesh_and_igl_blocked(built, tmp_path):
    with zipfile.ZipFile(built["legacy"]) as zf:
        zf.extractall(tmp_path)
    names = [".".join(["realy_build", *m.with_suffix("").parts]).removesuffix(".__init__") for m in module_closure()]
    res = subprocess.run([sys.executable, "-c", BLOCKER, str(tmp_path / ADDON_ID), *names], capture_output=True,
                         text=True, timeout=120, cwd=tmp_path)
    assert res.returncode == 0, res.stderr[-2000:]
    doc = json.loads(res.stdout)
    assert doc["leaked"] == []
    assert len(doc["files"]) == len(names)
    assert all(Path(f).is_relative_to(tmp_path / ADDON_ID / "realy_build") for f in doc["files"].values())


def test_blenders_validator_accepts_the_extension_zip(built):
    cli = needs_wheel()
    t0 = time.perf_counter()
    res = subprocess.run([sys.executable, str(cli), "validate", str(built["ext"])], capture_output=True, text=True,
                         timeout=120)
    TIMES["validate"] = time.perf_counter() - t0
    assert res.returncode == 0, (res.stdout + res.stderr)[-2000:]
    assert "Success" in res.stdout or "success" in res.stdout.lower(), res.stdout
    with zipfile.ZipFile(built["ext"]) as zf:  # the extension layout: the manifest at the top
        assert "blender_manifest.toml" in zf.namelist() and "__init__.py" in zf.namelist()


INSTALL_EXTENSION = """
import json, sys, time
import numpy as np
zip_path, obj, kp, saved, report, legacy = sys.argv[1:7]
import bpy
import addon_utils
t0 = time.perf_counter()
bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True)
t_install = time.perf_counter() - t0
name = "bl_ext.user_default.realy_blender"
enabled = name in bpy.context.preferences.addons and addon_utils.check(name)[1]
bpy.ops.wm.read_homefile(use_empty=True)
bpy.ops.realy.import_mesh(filepath=obj)
ob = bpy.context.active_object
mesh = ob.data
n_tri = sum(p.loop_total - 2 for p in mesh.polygons)
bpy.ops.realy.load_keypoints(filepath=kp)
bpy.ops.realy.save_keypoints(filepath=saved, format="BARYCENTRIC")
loaded = sorted(m for m in sys.modules if m.startswith(name + ".realy_build"))
# Blender 4.2+ takes the legacy zip too: its folder holds the manifest, so it replaces the same extension
import os
ui = os.path.join(os.path.dirname(sys.modules[name].__file__), "ui.py")
os.remove(ui)
legacy_ok = bpy.ops.extensions.package_install_files(filepath=legacy, repo="user_default", enable_on_install=True)
legacy_ok = legacy_ok == {"FINISHED"} and os.path.isfile(ui) and name in bpy.context.preferences.addons
json.dump({"enabled": bool(enabled), "install_s": t_install, "module_file": sys.modules[name].__file__,
           "mesh_file": sys.modules[name + ".realy_build.core.mesh"].__file__,
           "vertices": len(mesh.vertices), "triangles": n_tri, "loaded": loaded,
           "suite_realy_build_loaded": "realy_build" in sys.modules, "legacy_as_extension": legacy_ok,
           "heavy": sorted({m.split(".")[0] for m in sys.modules} & {"scipy", "trimesh", "igl", "cholespy"})},
          open(report, "w"))
"""


def test_the_extension_installs_enables_and_works_in_a_throwaway_profile(built, tmp_path):
    needs_wheel()
    data = realy_data()
    profile, saved, report = tmp_path / "profile", tmp_path / "x.txt", tmp_path / "report.json"
    env = {**os.environ, "BLENDER_USER_RESOURCES": str(profile)}
    t0 = time.perf_counter()
    res = subprocess.run([sys.executable, "-c", INSTALL_EXTENSION, str(built["ext"]), str(data / "HIFI3D.obj"),
                          str(data / "HIFI3D.txt"), str(saved), str(report), str(built["legacy"])],
                         capture_output=True, text=True, timeout=180, env=env, cwd=tmp_path)
    TIMES["bpy wheel: install + enable + operators (subprocess)"] = time.perf_counter() - t0
    assert res.returncode == 0 and report.is_file(), (res.stdout + res.stderr)[-3000:]
    doc = json.loads(report.read_text())
    TIMES["bpy wheel: package_install_files"] = doc["install_s"]
    assert doc["enabled"]
    installed = profile / "extensions" / "user_default" / ADDON_ID
    assert Path(doc["module_file"]) == installed / "__init__.py"
    assert Path(doc["mesh_file"]) == installed / "realy_build" / "core" / "mesh.py"
    assert not doc["suite_realy_build_loaded"] and doc["heavy"] == []  # relative imports only, numpy only
    packed = {f"{MODULE}." + ".".join(["realy_build", *m.with_suffix("").parts]).removesuffix(".__init__")
              for m in module_closure()}
    assert set(doc["loaded"]) <= packed and f"{MODULE}.realy_build.core.keypoints" in doc["loaded"]
    assert (doc["vertices"], doc["triangles"]) == (20481, 40832)
    want, got = read_barycentric(data / "HIFI3D.txt"), read_barycentric(saved)
    assert np.array_equal(got.triangles, want.triangles)
    np.testing.assert_allclose(got.weights, want.weights, atol=1e-6)
    assert doc["legacy_as_extension"]


INSTALL_LEGACY = """
import json, sys, traceback
import bpy
import addon_utils
zip_path, obj, kp, saved, report = sys.argv[sys.argv.index("--") + 1:]
bpy.ops.preferences.addon_install(filepath=zip_path)
mod = addon_utils.enable("realy_blender", default_set=True, handle_error=None)
bpy.ops.wm.read_homefile(use_empty=True)
bpy.ops.realy.import_mesh(filepath=obj)
mesh = bpy.context.active_object.data
bpy.ops.realy.load_keypoints(filepath=kp)
bpy.ops.realy.save_keypoints(filepath=saved, format="BARYCENTRIC")
json.dump({"enabled": mod is not None, "module_file": mod.__file__, "version": list(bpy.app.version),
           "vertices": len(mesh.vertices), "triangles": sum(p.loop_total - 2 for p in mesh.polygons)},
          open(report, "w"))
"""


def test_the_legacy_zip_installs_and_works_in_blender_34(built, tmp_path):
    blender = shutil.which("blender")
    if blender is None:
        pytest.skip("no blender binary on PATH (Debian's Blender 3.4)")
    data = realy_data()
    scripts, saved, report = tmp_path / "scripts", tmp_path / "x.txt", tmp_path / "report.json"
    env = {**os.environ, "BLENDER_USER_SCRIPTS": str(scripts), "BLENDER_USER_CONFIG": str(tmp_path / "config")}
    t0 = time.perf_counter()
    res = subprocess.run([blender, "-b", "--factory-startup", "--python-exit-code", "1", "--python-expr",
                          INSTALL_LEGACY, "--", str(built["legacy"]), str(data / "HIFI3D.obj"),
                          str(data / "HIFI3D.txt"), str(saved), str(report)],
                         capture_output=True, text=True, timeout=180, env=env, cwd=tmp_path)
    TIMES["Blender 3.4: install + enable + import (subprocess)"] = time.perf_counter() - t0
    assert res.returncode == 0 and report.is_file(), (res.stdout + res.stderr)[-3000:]
    doc = json.loads(report.read_text())
    assert doc["enabled"] and doc["version"][:2] == [3, 4]
    assert Path(doc["module_file"]) == scripts / "addons" / ADDON_ID / "__init__.py"
    assert (doc["vertices"], doc["triangles"]) == (20481, 40832)
    assert np.array_equal(read_barycentric(saved).triangles, read_barycentric(data / "HIFI3D.txt").triangles)


def test_the_zips_are_deterministic_and_a_rebuild_replaces_them(built, tmp_path):
    again = build_addon(tmp_path / "again")
    assert again["extension_zip"].read_bytes() == built["ext"].read_bytes()
    assert again["legacy_zip"].read_bytes() == built["legacy"].read_bytes()
    res = build_addon(tmp_path / "again")  # an earlier output of this command is replaced
    assert sorted(p.name for p in (tmp_path / "again").iterdir()) == sorted(
        [".realy-output", res["extension_zip"].name, res["legacy_zip"].name])


def test_without_the_wheel_the_same_zip_is_written_with_a_note(built, tmp_path, monkeypatch):
    monkeypatch.setattr(addon_build, "extension_cli", lambda: None)
    res = build_addon(tmp_path / "plain")
    assert not res["validated"] and "not validated" in res["note"]
    assert res["extension_zip"].read_bytes() == built["ext"].read_bytes()  # Blender's CLI, sorted: the same bytes


def _fake_addon(tmp_path: Path, body: str) -> Path:
    src = tmp_path / ADDON_ID
    shutil.copytree(DEFAULT_SOURCE, src, ignore=shutil.ignore_patterns("realy_build", "__pycache__", "tests"))
    (src / "extra_ops.py").write_text(textwrap.dedent(body))
    return src


@pytest.mark.parametrize("body, expect", [
    ("from .realy_build.core.geometry import vertex_normals\n", "geometry.py: line"),
    ("def f():\n    from .realy_build import template_masks\n", "template_masks.py: line"),
    ("import realy_build.core.mesh\n", "imports realy_build.core.mesh absolutely"),
    ("from .realy_build.core.nothing_here import x\n", "not a module of"),
])
def test_a_module_blender_cannot_import_stops_the_build(tmp_path, body, expect):
    """A closure module needing scipy (geometry, template_masks), an absolute import of the suite, a
    missing module: one line naming the file, nothing written."""
    src = _fake_addon(tmp_path, body)
    with pytest.raises(InputError) as info:
        build_addon(tmp_path / "out", src)
    line = info.value.line()
    assert expect in line and "\n" not in line, line
    if "geometry" in body or "template_masks" in body:
        assert "Blender's own Python does not have" in line
    assert not (tmp_path / "out").exists()


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


def test_unusable_out_folders_are_refused_with_one_line_and_nothing_written(tmp_path, capsys):
    a_file = tmp_path / "taken"
    a_file.write_text("keep")
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    before = sorted(p.name for p in DEFAULT_SOURCE.iterdir())
    cases = [(a_file, "is a file"), (DEFAULT_SOURCE, "is the input"), (DEFAULT_SOURCE.parent, "contains the input"),
             (DEFAULT_SOURCE / "dist", "inside the sources"), (foreign, "not an output of realy-build addon")]
    for out, expect in cases:
        assert build_main(["addon", "--out", str(out)]) == 2, out
        line = _one_error_line(capsys)
        assert expect in line and line.startswith("realy-build addon"), line
    assert a_file.read_text() == "keep"
    assert sorted(p.name for p in foreign.iterdir()) == ["notes.txt"]
    assert sorted(p.name for p in DEFAULT_SOURCE.iterdir()) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["foreign", "taken"]


def test_help_explains_both_zips(capsys):
    with pytest.raises(SystemExit):
        build_main(["addon", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "Blender 4.2 and later, as an extension" in text and "Install from Disk" in text
    assert "Blender 3.4 to 4.1, as a legacy add-on" in text and "Add-ons > Install" in text


def teardown_module(module):
    if TIMES:
        print("\ntest_addon_package timings: " + "; ".join(
            f"{k} {v:.2f} s" if isinstance(v, float) else f"{k} {v}" for k, v in TIMES.items()))

