"""The add-on's tests, run two ways with the same files:

* in the suite's Python with the bpy 5.0.1 wheel (collected by ``scripts/test.sh`` with the rest);
* inside Debian's Blender 3.4 (``tests/test_addon_blender34.py`` runs ``blender -b --python-expr
  "pytest.main(...)"`` on this folder).

The add-on is enabled from ``blender_addon/`` through ``addon_utils`` (a legacy add-on, as a
developer links it); ``tests/test_addon_package.py`` covers the built extension zip. Each test starts
from an empty scene (``read_homefile(use_empty=True)``, which keeps add-ons enabled).
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

bpy = pytest.importorskip("bpy")

sys.path.insert(0, str(Path(__file__).resolve().parent))  # addon_helpers
from addon_helpers import ADDON  # noqa: E402


def _registered() -> bool:
    if ADDON not in bpy.context.preferences.addons:  # its preferences are gone with a reset too
        return False
    try:
        bpy.ops.realy.import_mesh.get_rna_type()
    except (AttributeError, KeyError):
        return False
    return True


def _ensure_enabled() -> None:
    """Re-enable the add-on when another test file in the same process (the renderer's) reset Blender
    with ``read_factory_settings``, which unregisters add-ons and forgets their preferences."""
    if not _registered():
        import addon_utils

        addon_utils.disable(ADDON, default_set=True)
        _enable()


def _enable():
    import addon_utils

    mod = addon_utils.enable(ADDON, default_set=True, handle_error=None)
    assert mod is not None and _registered(), "the add-on did not enable"
    return mod


@pytest.fixture(scope="session", autouse=True)
def addon():
    import addon_utils

    mod = _enable()
    yield mod
    addon_utils.disable(ADDON, default_set=True)


@pytest.fixture(scope="module", autouse=True)
def registered(addon):
    """Before a module's own module-scoped fixtures: the add-on is registered."""
    _ensure_enabled()
    yield


@pytest.fixture(autouse=True)
def empty_scene(registered):
    """An empty scene, with the add-on registered."""
    _ensure_enabled()
    bpy.ops.wm.read_homefile(use_empty=True)
    yield
