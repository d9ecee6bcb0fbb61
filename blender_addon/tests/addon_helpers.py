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
