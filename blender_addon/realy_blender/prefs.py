"""The add-on's preferences: where the user's realy-suite environment is."""

from __future__ import annotations

import os
from pathlib import Path

import bpy
from bpy.props import StringProperty

from .realy_build.core.errors import InputError

#: The environment variable read when the preference is empty (handy for batch scripts and tests).
ENV_VARIABLE = "REALY_SUITE_ENV"


class REALY_AddonPreferences(bpy.types.AddonPreferences):
    bl_idname = __package__

    environment: StringProperty(
        name="realy-suite environment",
        description="The Python environment where realy-suite is installed: its folder (holding bin/realy-build) "
                    "or its python. The stages run there, as subprocesses",
        subtype="FILE_PATH", default="")

    def draw(self, context):
        self.layout.prop(self, "environment")
        try:
            self.layout.label(text=f"realy-build: {command_path('realy-build')}", icon="CHECKMARK")
        except InputError as exc:
            self.layout.label(text=exc.problem, icon="ERROR")


def preferences():
    addon = bpy.context.preferences.addons.get(__package__)
    return None if addon is None else addon.preferences


def environment_setting() -> str:
    prefs = preferences()
    value = prefs.environment if prefs is not None else ""
    return value or os.environ.get(ENV_VARIABLE, "")


def command_path(name: str) -> Path:
    """The ``bin/NAME`` script of the user's environment, or a one-line :class:`InputError` saying
    what to set."""
    setting = environment_setting()
    if not setting:
        raise InputError("the realy-suite environment is not set: Edit > Preferences > Add-ons > REALY Suite > "
                         "'realy-suite environment' (the folder of the Python environment where realy-suite is "
                         f"installed), or the {ENV_VARIABLE} environment variable")
    root = Path(bpy.path.abspath(setting)).expanduser()
    if root.is_file() or (not root.exists() and root.name.startswith("python")):
        root = root.parent.parent if root.parent.name in ("bin", "Scripts") else root.parent
    for candidate in (root / "bin" / name, root / "Scripts" / f"{name}.exe", root / name):
        if candidate.is_file() and os.access(candidate, os.X_OK):
            return candidate
    raise InputError(f"the realy-suite environment {str(root)!r} has no {name} (is realy-suite installed there? "
                     "`pip install realy-suite` in that environment, or point the preference at the right one)")


def register():
    bpy.utils.register_class(REALY_AddonPreferences)


def unregister():
    bpy.utils.unregister_class(REALY_AddonPreferences)
