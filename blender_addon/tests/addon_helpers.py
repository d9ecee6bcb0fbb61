"""Helpers of the add-on's tests (a module of its own: ``tests/conftest.py`` of the suite is also a
``conftest`` module, so test files import these from here)."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

bpy = pytest.importorskip("bpy")

ADDON_PARENT = Path(__file__).resolve().parents[1]
ADDON = "realy_blender"
ROOT = ADDON_PARENT.parent
ANCHORS = ROOT.parent / "shared" / "anchors"
REALY_DATA = ANCHORS / "realy_data"
if str(ADDON_PARENT) not in sys.path:  # tests import the add-on's own copy: realy_blender.realy_build
    sys.path.append(str(ADDON_PARENT))


def anchor(*parts) -> Path:
    path = ANCHORS.joinpath(*parts)
    if not path.exists():
        if os.environ.get("REALY_REQUIRE_DATA") == "1":
            pytest.fail(f"reference data missing: {path}")
        pytest.skip(f"reference data missing: {path}")
    return path


def active():
    return bpy.context.view_layer.objects.active


def import_template(name: str = "HIFI3D"):
    """A REALY template imported through the add-on, and its keypoint file."""
    obj_path = anchor("realy_data", f"{name}.obj")
    assert bpy.ops.realy.import_mesh(filepath=str(obj_path)) == {"FINISHED"}
    return active(), anchor("realy_data", f"{name}.txt")


def scene_state() -> dict:
    """Everything an operator might change: objects, their ID properties, groups and attributes."""
    out = {}
    for obj in bpy.data.objects:
        keys = {k: (list(obj[k]) if hasattr(obj[k], "__len__") and not isinstance(obj[k], str) else obj[k])
                for k in obj.keys() if k.startswith("realy_")}
        extra = {}
        if obj.type == "MESH":
            extra = {"groups": sorted(g.name for g in obj.vertex_groups),
                     "attributes": sorted(a.name for a in obj.data.attributes)}
        out[obj.name] = (obj.type, keys, extra)
    out["collections"] = sorted(c.name for c in bpy.data.collections)
    out["cameras"] = sorted(c.name for c in bpy.data.cameras)
    return out


def grid_face(n: int = 41, half: float = 5.0):
    """A smooth dome over an ``n`` x ``n`` grid (x, y in [-half, half], symmetric about x = 0):
    ``(vertices (n*n, 3), triangles)``, a stand-in for a scan needing no reference data."""
    import numpy as np

    x = np.linspace(-half, half, n)
    X, Y = np.meshgrid(x, x)
    V = np.stack([X.ravel(), Y.ravel(), 2.0 * np.exp(-(X.ravel() ** 2 + Y.ravel() ** 2) / 20.0)], axis=1)
    i = np.arange(n - 1)
    a = (i[:, None] * n + i[None, :]).ravel()
    T = np.concatenate([np.stack([a, a + 1, a + n + 1], 1), np.stack([a, a + n + 1, a + n], 1)])
    return V, T


def write_built_subject(root: Path, subject: str = "1", check=(31, 35), uncertainty: bool = True) -> dict:
    """A small benchmark folder as ``realy-build run`` leaves one subject: ``work/<id>/align/aligned.obj``
    (:func:`grid_face`), ``REALY_HIFI3D_keypoints/<id>.obj`` (85 grid vertices, left/right pairs
    mirror images of each other) and ``work/<id>/wrap/keypoint_uncertainty.json`` (``check``)."""
    import json

    import numpy as np
    from realy_blender.realy_build.core.keypoints import MIRROR, N_REALY
    from realy_blender.realy_build.core.mesh import Mesh
    from realy_blender.realy_build.core.obj import write_obj, write_points_obj

    n = 41
    V, T = grid_face(n)
    rng = np.random.default_rng(int(subject) if subject.isdigit() else 7)
    col, row = np.zeros(N_REALY, dtype=np.int64), rng.integers(4, n - 4, N_REALY)
    for k in range(N_REALY):
        partner = MIRROR[k]
        if partner == k:
            col[k] = n // 2
        elif k < partner:
            col[k] = rng.integers(n // 2 + 2, n - 4)
            col[partner], row[partner] = n - 1 - col[k], row[k]
    points = V[row * n + col]
    write_obj(root / "work" / subject / "align" / "aligned.obj", Mesh(V, T), precision=9)
    write_points_obj(root / "REALY_HIFI3D_keypoints" / f"{subject}.obj", points)
    unc = np.round(0.05 + 0.01 * np.arange(N_REALY) % 0.2, 4)
    unc[list(check)] = [0.9 - 0.1 * i for i in range(len(check))]
    doc = {"subject": subject, "uncertainty_mm": unc.tolist(), "posterior_sd_mm": unc.tolist(),
           "disagreement_mm": [0.0] * N_REALY, "check": list(check), "threshold_mm": 0.3, "index_base": 0}
    path = root / "work" / subject / "wrap" / "keypoint_uncertainty.json"
    if uncertainty:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(doc, indent=1) + "\n")
    from realy_blender.realy_build.core.keypoints import read_points

    return {"vertices": V, "triangles": T, "points": read_points(root / "REALY_HIFI3D_keypoints" / f"{subject}.obj"),
            "uncertainty_mm": unc, "check": list(check),
            "aligned": root / "work" / subject / "align" / "aligned.obj",
            "keypoints": root / "REALY_HIFI3D_keypoints" / f"{subject}.obj", "uncertainty": path,
            "refined": root / "refined" / f"{subject}.obj"}
