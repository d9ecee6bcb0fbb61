"""The add-on's tests, run two ways with the same files:

* in the suite's Python with the bpy 5.0.1 wheel (collected by ``scripts/test.sh`` with the rest);
* inside Debian's Blender 3.4 (``tests/test_addon_blender34.py`` runs ``blender -b --python-expr
  "pytest.main(...)"`` on this folder).

The add-on is enabled from ``blender_addon/`` through ``addon_utils`` (a legacy add-on, as a
developer links it); ``tests/test_addon_package.py`` covers the built extension zip. Each test starts
from an empty scene (``read_homefile(use_empty=True)``, which keeps add-ons enabled).
"""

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


def anchor(*parts) -> Path:
    path = ANCHORS.joinpath(*parts)
    if not path.exists():
        if os.environ.get("REALY_REQUIRE_DATA") == "1":
            pytest.fail(f"reference data missing: {path}")
        pytest.skip(f"reference data missing: {path}")
    return path


@pytest.fixture(scope="session", autouse=True)
def addon():
    import addon_utils

    if str(ADDON_PARENT) not in sys.path:
        sys.path.append(str(ADDON_PARENT))
    mod = addon_utils.enable(ADDON, default_set=True, handle_error=None)
    assert mod is not None, "the add-on did not enable"
    yield mod
    addon_utils.disable(ADDON, default_set=True)


@pytest.fixture(autouse=True)
def empty_scene(addon):
    bpy.ops.wm.read_homefile(use_empty=True)
    yield


@pytest.fixture
def core(addon):
    """The add-on's own copy of the suite's numpy-only modules (``realy_blender.realy_build``)."""
    import importlib

    return importlib.import_module(f"{ADDON}.realy_build")
