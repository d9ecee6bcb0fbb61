"""The render stage: a scan's REALY views (RGB, planar depth, mask, cameras, lights, the cropped
set), written as one folder that appears complete or not at all."""

from __future__ import annotations

import contextlib
import json
import logging
import time
from pathlib import Path

import numpy as np

from .. import provenance
from ..core import exr, png
from ..core.camera import CONVENTIONS, Camera
from ..core.fileio import staged_dir
from .plan import OWNER, crop_window, plan_views, prepare_render, resample
from .scene import (
    _bpy,
    cycles_render,
    emission_material,
    image_format,
    new_scene,
    render_depth,
    set_camera,
    set_clipping,
    set_lights,
)

log = logging.getLogger(__name__)

#: The staging folders of the renders running in this process: what the command line's SIGTERM
#: watcher removes when it has to end the process in the middle of a Cycles render.
ACTIVE_STAGING: list[Path] = []


def render_subject(mesh_path: str | Path, out_dir: str | Path, config: dict | str = "realy", seed: int = 0, *,
                   subject: str | None = None, markers: list[tuple] | None = None, quiet: bool = False,
                   out_flag: str = "--out") -> dict:
    """Render every view of one mesh in the running Blender session; returns the manifest.

    Everything is checked first, before any Blender work (:func:`~.plan.prepare_render`): a
    problem is one :class:`~realy_build.core.errors.UsageError` / ``InputError`` line, and nothing
    is written. ``markers``: optional (xyz, radius, rgb) emissive spheres added to the scene (the
    projection test places them on the surface). The output folder (marked as this command's with
    ``.realy-output``) is replaced as a whole, at the end; only an earlier output of this command
    or an empty folder is ever replaced.
    """
    job = prepare_render(mesh_path, out_dir, config, seed, subject=subject, out_flag=out_flag)
    mesh_path, out_dir, cfg, seed, subject, mesh, texture = (job.mesh_path, job.out_dir, job.cfg, job.seed,
                                                              job.subject, job.mesh, job.texture)
    bpy = _bpy()

    def warn(msg):
        log.warning("subject %s: %s", subject, msg)

    if texture is None and mesh.vertex_colors is None:
        warn("no texture or vertex colours: rendering with a plain skin-like material")
    views = plan_views(mesh, cfg, seed)

    scene, cam_obj, sampler = new_scene(bpy, cfg, mesh, texture, mesh.vertex_colors is not None, subject, warn)
    for i, (xyz, radius, rgb) in enumerate(markers or []):
        bpy.ops.mesh.primitive_uv_sphere_add(segments=24, ring_count=12, radius=radius, location=tuple(xyz))
        marker = bpy.context.active_object
        marker.data.materials.append(emission_material(bpy, f"marker_{i}", rgb, 4.0))
        for ray in ("diffuse", "glossy", "transmission", "volume_scatter", "shadow"):
            setattr(marker, f"visible_{ray}", False)  # seen by the camera only: no glow, no shadow
    set_clipping(cam_obj, float(np.linalg.norm(views[0]["camera"].centre - views[0]["target"])),
                  float(np.ptp(mesh.vertices, axis=0).max()))

    lights: list = []
    mm_per_unit = cfg["output"]["mm_per_unit"]
    common = {"subject": subject, "mesh": str(mesh_path.resolve()), "config": cfg["name"], "seed": seed,
              "blender": bpy.app.version_string, "units": {"mm_per_unit": mm_per_unit, "depth": "mesh units",
                                                              "scene": "Blender units = mesh units"},
              "conventions": CONVENTIONS, "cycles": {**cfg["cycles"], **sampler},
              "made_by": provenance()}
    records = []
    with staged_dir(out_dir, owner=OWNER) as tmp, _staging(tmp):  # the folder appears complete or not at all
        t_all = time.perf_counter()
        size, margin = cfg["output"]["crop_size"], cfg["output"]["crop_margin"]
        crops = []
        for k, view in enumerate(views):
            t0 = time.perf_counter()
            cam = set_camera(bpy, cam_obj, view["camera"])  # as Blender holds it
            lights = set_lights(bpy, view["lights"], lights)
            name = view["name"]
            image_format(scene, "PNG")
            cycles_render(bpy, tmp / f"{name}_blender.png")
            # re-encoded without Blender's metadata (render times, dates): identical files per seed
            rgb = png.read_png(tmp / f"{name}_blender.png")
            (tmp / f"{name}_blender.png").unlink()
            depth = render_depth(bpy, scene, tmp / f"{name}_z.exr")
            files = _write_view(tmp, name, cam, depth, view, common, rgb)
            records.append({"name": name, "kind": view["kind"], "angle_from_frontal_deg": view["angle_deg"],
                            **files, **{k2: v for k2, v in cam.to_json().items() if k2 != "conventions"},
                            "seconds": round(time.perf_counter() - t0, 2)})
            if size:  # the crop's depth is rendered through the crop's own camera: exact, not resampled
                x0, y0, side = crop_window(depth > 0, margin)
                crop_cam = set_camera(bpy, cam_obj, cam.cropped(x0, y0, side, size))
                crops.append((crop_cam, (x0, y0, side), render_depth(bpy, scene, tmp / f"{name}_crop_z.exr")))
            if not quiet:
                log.info("%s: %s (%d/%d) %.1f s", subject, name, k + 1, len(views), records[-1]["seconds"])
        manifest = {**common, "views": records, "seconds": round(time.perf_counter() - t_all, 2)}
        if size:
            manifest["crop"] = f"crop{size}/views.json"
            _write_crops(tmp, tmp / f"crop{size}", records, crops, common)
        (tmp / "views.json").write_text(json.dumps(manifest, indent=1))
    return manifest


@contextlib.contextmanager
def _staging(folder: Path):
    ACTIVE_STAGING.append(folder)
    try:
        yield
    finally:
        ACTIVE_STAGING.remove(folder)


def _write_view(folder: Path, name: str, cam: Camera, depth: np.ndarray, view: dict | None, common: dict,
                rgb: np.ndarray | None = None, **extra) -> dict:
    """Depth EXR, mask PNG, camera JSON (+ light JSON, + RGB PNG when given) of one view."""
    files = {"rgb": f"{name}_rgb.png", "depth": f"{name}_depth.exr", "mask": f"{name}_mask.png",
             "camera": f"{name}_camera.json"}
    if rgb is not None:
        png.write_png(folder / files["rgb"], rgb)
    exr.write_exr(folder / files["depth"], {"Y": depth})
    png.write_png(folder / files["mask"], depth > 0)
    info = {"view": name, "depth_file": files["depth"], "depth_channel": "Y", "units": common["units"], **extra}
    if view is not None:
        files["light"] = f"{name}_light.json"
        info.update(kind=view["kind"], angle_from_frontal_deg=view["angle_deg"])
        (folder / files["light"]).write_text(json.dumps({"view": name, "lights": view["lights"],
                                                         "world": "black, strength 0"}, indent=1))
    (folder / files["camera"]).write_text(json.dumps(cam.to_json(**info), indent=1))
    return files


def _write_crops(src: Path, dst: Path, records: list[dict], crops: list, common: dict) -> None:
    """The cropped set: colour resampled from the full view, depth as rendered by the crop camera."""
    dst.mkdir()
    out = []
    for rec, (cam, (x0, y0, side), depth) in zip(records, crops):
        rgb = resample(png.read_png(src / rec["rgb"]), x0, y0, side, cam.width, False)
        window = {"x0": x0, "y0": y0, "side": side,
                  "units": "pixels of the full view; x0, y0 are the window's outer edge (pixel centres on integers)"}
        files = _write_view(dst, rec["name"], cam, depth, None, common, np.clip(np.rint(rgb), 0, 255).astype(np.uint8),
                            crop_of=rec["rgb"], window=window)
        out.append({"name": rec["name"], **files, **{k: v for k, v in cam.to_json().items() if k != "conventions"},
                    "window": window})
    (dst / "views.json").write_text(json.dumps({**common, "views": out}, indent=1))
