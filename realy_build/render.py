"""Render a scan's REALY views (RGB, planar depth, mask, cameras, lights) with Cycles on the CPU.

Three entry points, the same options and outputs:

    blender -b -P realy_build/render.py -- --mesh SCAN --config realy --out DIR [--seed N]
    python -m realy_build.render --mesh SCAN --config realy --out DIR [--seed N]      (bpy wheel)
    realy-render --mesh SCAN --config realy --out DIR [--seed N]                      (bpy wheel)
    realy_build.render.render_subject(mesh_path, out_dir, config, seed)  (one Blender session)

This file is the script; the code is in :mod:`realy_build.rendering` (``plan`` without bpy,
``scene``, ``views``, ``cli``).

Inside Blender's own Python only bpy, numpy and the standard library are imported: the geometry
here comes from ``realy_build.core`` (numpy only), images are written by ``core.png`` and
``core.exr``. Works with Blender 3.4 (Debian) to 5.x.

Per view ``view_NN`` the output folder holds ``_rgb.png`` (8-bit sRGB, black background),
``_depth.exr`` (float32 planar depth in mesh units, 0 = no surface, one channel), ``_mask.png``,
``_camera.json`` (K, R, t in the OpenCV world-to-camera convention, with the conventions written
inside) and ``_light.json``; ``views.json`` lists them all; ``crop512/`` holds the square crops
around the face resampled to 512 x 512 with K adjusted. The folder appears complete or not at
all: everything is rendered into a hidden sibling folder that is renamed at the end.

Before any Blender work every argument, the config, the mesh with its MTL and textures and the
output folder are checked: a problem is one line ``realy-render: error: ...`` and exit code 2,
with nothing written. ``--out`` may be new, empty or an earlier output of this command (marked by
a ``.realy-output`` file); a folder that holds an input, a file, or anything else is refused.
SIGTERM (exit 143) or Ctrl-C (130), also in the middle of a Cycles render, removes the staging
folder at once; one left by a killed process (SIGKILL) is removed by the next run beside it.

A Blender built without OpenImageDenoise (Debian's 3.4) cannot denoise the preset's 4 samples: it
renders ``cycles.without_denoiser`` instead (the sample count measured to keep the preset's
quality without denoising), says so in one warning line and records it in views.json
(``"cycles": {"denoise": false, "denoiser_missing": true, "samples": N, "samples_requested": 4,
"quality_fallback": ...}``).

Depth comes from Cycles' Z pass in a second, one-sample render of each view with a 0.01 px pixel
filter, so that every depth value is the surface seen through the pixel centre (the RGB render
uses the usual 1.5 px filter and many samples).
"""

from __future__ import annotations

import sys
from pathlib import Path

if __package__ in (None, ""):  # run as a script (blender -P): make the package importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from realy_build.rendering.cli import build_parser, main  # noqa: E402
from realy_build.rendering.plan import frontal_camera, plan_views  # noqa: E402
from realy_build.rendering.scene import PreviewScene, blender_camera  # noqa: E402
from realy_build.rendering.views import render_subject  # noqa: E402

__all__ = ["PreviewScene", "blender_camera", "build_parser", "frontal_camera", "main", "plan_views", "render_subject"]

if __name__ == "__main__":
    code = main()
    sys.stdout.flush()
    sys.stderr.flush()
    if code:
        sys.exit(code)
