"""The layers of CONTRIBUTING.md, checked by reading every module's imports (ast, nothing run),
and the numpy-only modules imported with scipy, libigl, cholespy, trimesh and bpy blocked.

Layers, lowest first (a module imports its own layer or lower ones, never a higher one):

0. files: formats and numpy-only helpers (imported inside Blender's own Python)
1. core: geometry, NICP, solvers, figures (numpy, scipy, libigl, cholespy, cvxopt's CHOLMOD, pymetis;
   trimesh as a baseline)
2. inputs: templates, template masks, detectors, render settings and view planning, the Blender scene
3. stages: align, wrap, masks, synth, render (views); a stage never imports another stage
4. pipelines and CLIs: where stages and the evaluation meet

``realy_eval`` uses layers 0-1 only and reads what the stages write; it never imports a stage or bpy.
Only ``realy_build.rendering.scene`` and ``realy_build.rendering.views`` import bpy.
"""

from __future__ import annotations

import ast
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = {"realy_build": ROOT / "realy_build", "realy_eval": ROOT / "eval"}

FILES, CORE, INPUTS, STAGES, PIPELINES, EVAL = 0, 1, 2, 3, 4, "eval"
#: Module -> layer; a stage's group (its own modules may import each other).
LAYERS: dict[str, int | str] = {
    "realy_build": FILES,
    "realy_build.core": FILES,
    **{f"realy_build.core.{m}": FILES for m in (
        "errors", "fileio", "mesh", "obj", "ply", "keypoints", "camera", "exr", "png", "transforms", "layout",
        "face", "console", "guard", "scales", "maskfiles", "colormap")},
    "realy_build.render_config": FILES,
    "realy_build.rendering.plan": FILES,
    **{f"realy_build.core.{m}": CORE for m in ("geometry", "nicp", "sparse_solve", "figure", "region_cut",
                                                "shape_prior")},
    **{f"realy_build.{m}": INPUTS for m in ("data", "template_masks", "landmarks")},
    "realy_build.rendering": INPUTS,
    "realy_build.rendering.scene": INPUTS,
    **{f"realy_build.{m}": STAGES for m in ("align", "wrap", "masks", "synth")},
    **{f"realy_build.synth.{m}": STAGES for m in ("options", "shape", "subdivide", "layout", "predictions")},
    "realy_build.rendering.views": STAGES,
    **{f"realy_build.{m}": PIPELINES for m in ("cli", "demo", "render", "replacement", "addon_build",
                                                     "template_keypoints", "pipeline", "pipeline_tasks")},
    "realy_build.pipeline_report": CORE,
    "realy_build.rendering.cli": PIPELINES,
    **{f"realy_eval.{m}": EVAL for m in ("", "agreement", "basis", "basis_cli", "cli", "pipeline", "protocol",
                                           "report")},
    **{f"realy_eval.basis.{m}": EVAL for m in ("stack", "model", "measures", "figures", "files")},
}
LAYERS["realy_eval"] = LAYERS.pop("realy_eval.")

#: Third-party imports allowed per layer (the standard library is always allowed).
THIRD_PARTY = {
    FILES: {"numpy"},
    CORE: {"numpy", "scipy", "igl", "cholespy", "cvxopt", "pymetis", "trimesh", "matplotlib"},
    EVAL: {"numpy", "scipy", "igl", "cholespy", "cvxopt", "pymetis", "trimesh", "matplotlib", "tqdm", "threadpoolctl"},
}
BPY = {"bpy", "mathutils"}
BPY_MODULES = {"realy_build.rendering.scene", "realy_build.rendering.views"}
#: The modules that must import with numpy alone (in Blender's own Python).
NUMPY_ONLY = sorted(m for m, layer in LAYERS.items() if layer == FILES)


def _group(module: str) -> str:
    """A stage's group: ``realy_build.synth.shape`` -> ``realy_build.synth``."""
    parts = module.split(".")
    return ".".join(parts[:2]) if parts[0] == "realy_build" else parts[0]


def module_name(path: Path) -> str:
    for package, folder in PACKAGES.items():
        if folder in path.parents or path.parent == folder:
            rel = path.relative_to(folder).with_suffix("")
            parts = [p for p in rel.parts if p != "__init__"]
            return ".".join([package, *parts])
    raise ValueError(path)


def imports_of(source: str, module: str, is_package: bool) -> list[tuple[int, str]]:
    """(line, absolute module name) of every import in ``source``, function-level ones included."""
    out = []
    base = module.split(".") if is_package else module.split(".")[:-1]
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                stem = base[:len(base) - node.level + 1]
                target = ".".join(stem + ([node.module] if node.module else []))
            else:
                target = node.module
            out.append((node.lineno, target))
            for a in node.names:  # `from . import provenance` or `from .core import png`: maybe a module
                candidate = f"{target}.{a.name}"
                if candidate in LAYERS:
                    out.append((node.lineno, candidate))
    return out


def _own(name: str) -> str | None:
    """The project module an import names (the longest known prefix), else None."""
    parts = name.split(".")
    for k in range(len(parts), 0, -1):
        if ".".join(parts[:k]) in LAYERS:
            return ".".join(parts[:k])
    return None


def violations(source: str, module: str, is_package: bool = False) -> list[str]:
    """Every import of ``source`` (as module ``module``) that breaks the layers, as messages."""
    layer = LAYERS.get(module)
    if layer is None:
        return [f"{module}: not in the layer table of tests/test_layers.py (give the new module a layer)"]
    out = []
    for line, name in imports_of(source, module, is_package):
        top = name.split(".")[0]
        where = f"{module} line {line}: import of {name}"
        if top in BPY and module not in BPY_MODULES:
            out.append(f"{where}: only {', '.join(sorted(BPY_MODULES))} may import bpy")
            continue
        if top in ("realy_build", "realy_eval"):
            target = _own(name)
            if target is None:
                out.append(f"{where}: unknown project module")
                continue
            tl = LAYERS[target]
            if layer == EVAL:
                if tl != EVAL and tl not in (FILES, CORE):
                    out.append(f"{where}: realy_eval may use only the files and core layers, not layer {tl}")
            elif tl == EVAL:
                if layer != PIPELINES:
                    out.append(f"{where}: only the pipelines/CLI layer may import realy_eval")
            elif tl > layer:
                out.append(f"{where}: layer {layer} imports higher layer {tl}")
            elif tl == layer == STAGES and _group(target) != _group(module):
                out.append(f"{where}: a stage imports another stage")
            continue
        if top in sys.stdlib_module_names or top == "__future__":
            continue
        allowed = THIRD_PARTY.get(layer)
        if allowed is not None and top not in allowed:
            out.append(f"{where}: layer {layer} may not import {top}")
    return out


def _modules():
    for _package, folder in PACKAGES.items():
        for path in sorted(folder.rglob("*.py")):
            yield path, module_name(path)


def test_every_module_keeps_the_layers():
    found = []
    for path, module in _modules():
        found += violations(path.read_text(), module, path.name == "__init__.py")
    assert not found, "\n".join(found)


def test_the_layer_table_names_only_existing_modules():
    existing = {m for _, m in _modules()}
    assert not set(LAYERS) - existing, sorted(set(LAYERS) - existing)


@pytest.mark.parametrize("source, module, expect", [
    ("import scipy.sparse", "realy_build.core.mesh", "layer 0 may not import scipy"),
    ("from ..wrap import wrap", "realy_build.core.geometry", "imports higher layer 3"),
    ("from .wrap import wrap\n", "realy_build.align", "a stage imports another stage"),
    ("def f():\n    from realy_build.synth import SynthOptions\n", "realy_eval.basis",
     "realy_eval may use only the files and core layers"),
    ("def f():\n    import bpy\n", "realy_build.align", "may import bpy"),
    ("from realy_eval.cli import main", "realy_build.wrap", "only the pipelines/CLI layer may import realy_eval"),
    ("import numpy", "realy_build.new_module", "not in the layer table"),
])
def test_a_forbidden_import_is_named(source, module, expect):
    """The checker fails on each kind of break and names the import (what CONTRIBUTING.md promises)."""
    found = violations(source, module)
    assert found and expect in found[0], found


def test_allowed_imports_pass():
    assert violations("from .synth import options\nfrom .core.face import face_frame\n",
                      "realy_build.synth.layout") == []
    assert violations("from realy_eval.cli import main\nfrom .wrap import wrap\n", "realy_build.demo") == []


BLOCKER = """
import importlib.abc, sys
BLOCKED = {"scipy", "igl", "cholespy", "cvxopt", "pymetis", "trimesh", "bpy", "mathutils", "matplotlib", "cv2"}
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ImportError(f"blocked in this test: {name}")
        return None
sys.meta_path.insert(0, Block())
import importlib
for name in sys.argv[1:]:
    importlib.import_module(name)
leaked = sorted({m.split(".")[0] for m in sys.modules} & BLOCKED)
assert not leaked, leaked
print("imported", len(sys.argv) - 1)
"""


def _import_blocked(modules: list[str]) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", BLOCKER, *modules], capture_output=True, text=True, cwd=ROOT,
                          timeout=120)


def test_numpy_only_modules_import_without_scipy_igl_cholespy_trimesh_or_bpy():
    """What Blender's own Python (numpy only) can import: the files layer, one fresh process."""
    res = _import_blocked(NUMPY_ONLY)
    assert res.returncode == 0, res.stderr[-2000:]
    assert res.stdout.strip() == f"imported {len(NUMPY_ONLY)}"


def test_the_blocker_catches_a_scipy_import(tmp_path):
    """The same subprocess fails, naming scipy, when a numpy-only module pulls it in."""
    pkg = tmp_path / "fake_numpy_only.py"
    pkg.write_text(textwrap.dedent("""
        import numpy
        from scipy.spatial import cKDTree
    """))
    res = subprocess.run([sys.executable, "-c", BLOCKER, "fake_numpy_only"], capture_output=True, text=True,
                         cwd=tmp_path, timeout=120, env={"PYTHONPATH": str(tmp_path), "PATH": "/usr/bin:/bin"})
    assert res.returncode != 0 and "blocked in this test: scipy" in res.stderr, res.stderr[-1000:]


def test_an_eval_folder_in_the_working_directory_does_not_shadow_realy_eval(tmp_path):
    """Research repositories often have an eval/ folder or eval.py; ``realy_eval`` is not shadowed."""
    (tmp_path / "eval").mkdir()
    (tmp_path / "eval" / "__init__.py").write_text("raise RuntimeError('the user eval package was imported')\n")
    (tmp_path / "eval" / "basis.py").write_text("raise RuntimeError('the user eval.basis was imported')\n")
    code = "import realy_eval.basis as b, realy_eval.cli; print(b.__file__)"
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert res.returncode == 0, res.stderr[-1000:]
    assert Path(res.stdout.strip()) == ROOT / "eval" / "basis" / "__init__.py"


#: What the Blender add-on may import besides the standard library: Blender's own modules and numpy.
ADDON_THIRD_PARTY = {"bpy", "mathutils", "bpy_extras", "gpu", "gpu_extras", "blf", "addon_utils", "numpy"}
ADDON_DIR = ROOT / "blender_addon" / "realy_blender"


def addon_violations(source: str, where: str) -> list[str]:
    """Imports of an add-on module that Blender's own Python cannot satisfy: anything but the standard
    library, Blender's modules and numpy, and any suite module outside layer 0 (it comes relatively,
    through the packed ``realy_build``)."""
    out = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            names = [(node.lineno, a.name, 0) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            names = [(node.lineno, node.module or "", node.level)]
            if node.level and (node.module or "").startswith("realy_build"):
                names += [(node.lineno, f"{node.module}.{a.name}", node.level) for a in node.names
                          if f"{node.module}.{a.name}" in LAYERS]
        else:
            continue
        for line, name, level in names:
            if level:
                if name.startswith("realy_build"):
                    own = _own(name)
                    if own is None or LAYERS[own] != FILES:
                        out.append(f"{where} line {line}: {name} is not a numpy-only (layer 0) module")
                continue
            top = name.split(".")[0]
            if top in ("realy_build", "realy_eval"):
                out.append(f"{where} line {line}: absolute import of {name} (the add-on imports relatively)")
            elif top not in sys.stdlib_module_names and top != "__future__" and top not in ADDON_THIRD_PARTY:
                out.append(f"{where} line {line}: {name} is not available inside Blender")
    return out


def test_the_addon_imports_only_blender_numpy_and_layer_0():
    found = []
    files = [p for p in sorted(ADDON_DIR.glob("*.py"))]
    assert len(files) >= 10
    for path in files:
        found += addon_violations(path.read_text(), path.name)
    assert not found, "\n".join(found)


@pytest.mark.parametrize("source, expect", [
    ("import scipy.sparse", "not available inside Blender"),
    ("from .realy_build.core.geometry import vertex_normals", "not a numpy-only"),
    ("from .realy_build import template_masks", "not a numpy-only"),
    ("from realy_build.core.mesh import Mesh", "absolute import"),
])
def test_a_forbidden_addon_import_is_named(source, expect):
    found = addon_violations(source, "x.py")
    assert found and expect in found[0], found
