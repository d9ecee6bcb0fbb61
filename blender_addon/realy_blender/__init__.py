"""REALY Suite in Blender: import REALY data keeping vertex order, edit keypoints, paint region
masks, look at error maps and REALY cameras, and run the suite's stages from the sidebar.

A thin UI: inside Blender only bpy, numpy and the suite's numpy-only modules (``realy_build``'s
layer 0, packed into the add-on by ``realy-build addon``) are imported; the stages run as
subprocesses of the user's realy-suite environment (an add-on preference). Both a legacy add-on
(``bl_info``, Blender 3.4+) and a 4.2+ extension (``blender_manifest.toml``); relative imports only.
"""

bl_info = {
    "name": "REALY Suite",
    "author": "REALY Suite developers",
    "version": (0, 1, 0),
    "blender": (3, 4, 0),
    "location": "View3D > Sidebar > REALY",
    "description": "Keypoints, region masks, error maps and REALY cameras for 3D face benchmarks",
    "category": "Import-Export",
}

from . import (  # noqa: E402
    built_ops,
    camera_ops,
    draw,
    errormap_ops,
    import_ops,
    keypoint_ops,
    mask_ops,
    pick,
    prefs,
    props,
    stage_ops,
    ui,
)

_MODULES = (prefs, props, import_ops, built_ops, keypoint_ops, pick, mask_ops, errormap_ops, camera_ops, stage_ops,
            ui, draw)


def register():
    for module in _MODULES:
        module.register()


def unregister():
    for module in reversed(_MODULES):
        module.unregister()
