"""Render a scan's REALY views (RGB, planar depth, mask, cameras, lights) with Cycles on the CPU.

Three entry points, the same options and outputs:

    blender -b -P realy_build/render.py -- --mesh SCAN --config realy --out DIR [--seed N]
    python -m realy_build.render --mesh SCAN --config realy --out DIR [--seed N]      (bpy wheel)
    realy_build.render.render_subject(mesh_path, out_dir, config, seed)  (one Blender session)

Inside Blender's own Python only bpy, numpy and the standard library are imported: the geometry
here comes from ``realy_build.core`` (numpy only), images are written by ``core.png`` and
``core.exr``. Works with Blender 3.4 (Debian) to 5.x.

Per view ``view_NN`` the output folder holds ``_rgb.png`` (8-bit sRGB, black background),
``_depth.exr`` (float32 planar depth in mesh units, 0 = no surface, one channel), ``_mask.png``,
``_camera.json`` (K, R, t in the OpenCV world-to-camera convention, with the conventions written
inside) and ``_light.json``; ``views.json`` lists them all; ``crop512/`` holds the square crops
around the face resampled to 512 x 512 with K adjusted. The folder appears complete or not at
all: everything is rendered into a hidden sibling folder that is renamed at the end.

Depth comes from Cycles' Z pass in a second, one-sample render of each view with a 0.01 px pixel
filter, so that every depth value is the surface seen through the pixel centre (the RGB render
uses the usual 1.5 px filter and many samples).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from pathlib import Path

if __package__ in (None, ""):  # run as a script (blender -P): make the package importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from realy_build.core import exr, png  # noqa: E402
from realy_build.core.camera import (CONVENTIONS, Camera, intrinsics, look_at, orbit,  # noqa: E402
                                     rotation_angle_deg, sample_view_rotations)
from realy_build.core.errors import InputError  # noqa: E402
from realy_build.core.mesh_io import Mesh, read_mesh  # noqa: E402
from realy_build.render_config import load_config  # noqa: E402

BACKGROUND_Z = 1e9  # Cycles writes 1e10 where no surface is hit


# --------------------------------------------------------------------------- planning (numpy)

def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def frontal_camera(vertices: np.ndarray, cfg: dict) -> tuple[Camera, np.ndarray]:
    """The frontal camera of the distance rule and the point it looks at (bounding-box centre)."""
    cam_cfg, img = cfg["camera"], cfg["image"]
    W, H = img["width"], img["height"]
    K = intrinsics(cam_cfg["fx"], cam_cfg["fy"], cam_cfg["cx"], cam_cfg["cy"])
    fwd, up = _unit(cam_cfg["forward"]), _unit(cam_cfg["up"])
    if abs(fwd @ up) > 0.99:
        raise InputError("camera.forward and camera.up are (nearly) parallel", cfg.get("source"))
    v = vertices if len(vertices) <= 20000 else vertices[np.linspace(0, len(vertices) - 1, 20000).astype(int)]
    target = (v.min(axis=0) + v.max(axis=0)) / 2
    depth_extent = np.abs((v - target) @ fwd).max()

    def span(d):
        cam = look_at(K, W, H, target - fwd * d, target, up)
        uv, z = cam.project(v)
        return max((uv[:, 0].max() - uv[:, 0].min()) / W, (uv[:, 1].max() - uv[:, 1].min()) / H)

    lo, hi = depth_extent * 1.05 + 1e-9, depth_extent * 2 + 1.0
    while span(hi) > cam_cfg["fill"]:
        hi *= 2
    for _ in range(60):  # bisection: the span shrinks as the camera backs away
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if span(mid) > cam_cfg["fill"] else (lo, mid)
    return look_at(K, W, H, target - fwd * hi, target, up), target


def _light_setup(rng, preset_name: str, preset: dict, cam: Camera, target: np.ndarray, lcfg: dict) -> list[dict]:
    dist = float(np.linalg.norm(cam.centre - target))
    right, up, back = cam.R[0], -cam.R[1], -cam.R[2]
    out = []
    for light in preset["lights"]:
        jit = lcfg["direction_jitter_deg"]
        az = light["azimuth_deg"] + rng.uniform(-jit, jit)
        el = light["elevation_deg"] + rng.uniform(-jit, jit)
        a, e = np.radians(az), np.radians(el)
        direction = np.cos(e) * (np.sin(a) * right + np.cos(a) * back) + np.sin(e) * up
        r = light["distance"] * dist
        scale = 1.0 + rng.uniform(-lcfg["power_jitter"], lcfg["power_jitter"])
        power = light["energy"] * scale * (r * r if light["type"] != "SUN" else 1.0)
        out.append({"preset": preset_name, "type": light["type"], "azimuth_deg": float(az), "elevation_deg": float(el),
                    "position": (target + direction * r).tolist(), "target": target.tolist(),
                    "size": float(light["size"] * dist), "power_W" if light["type"] != "SUN" else "strength": float(power)})
    return out


def plan_views(mesh: Mesh, cfg: dict, seed: int) -> list[dict]:
    """Cameras and lights of every view: the frontal one, then ``views.random`` seeded ones.

    These are the planned cameras in float64; the renderer records the camera read back from
    Blender (float32 storage: within ~1e-7 relative of the plan), so the recorded K, R, t are
    exactly those the image was rendered with.
    """
    front, target = frontal_camera(mesh.vertices, cfg)
    vc = cfg["views"]
    rotations = [np.eye(3)] + sample_view_rotations(seed, vc["random"], vc["min_angle_deg"], vc["max_angle_deg"],
                                                    vc["max_roll_deg"], front.R)
    rng = np.random.default_rng([seed, 7])  # the lights' own stream: adding views keeps the cameras
    presets = cfg["lights"]["presets"]
    views = []
    for i, rot in enumerate(rotations):
        cam = orbit(front, target, rot)
        name = presets[int(rng.integers(len(presets)))]
        lights = _light_setup(rng, name, cfg["light_presets"][name], cam, target, cfg["lights"])
        views.append({"name": f"view_{i:02d}", "kind": "frontal" if i == 0 else "random", "camera": cam,
                      "angle_deg": rotation_angle_deg(cam.R, front.R), "lights": lights, "target": target})
    return views


def crop_window(mask: np.ndarray, margin: float) -> tuple[float, float, float]:
    """Square window (x0, y0, side) in pixel-edge units around the mask's bounding box."""
    v, u = np.nonzero(mask)
    if u.size == 0:
        h, w = mask.shape
        return -0.5, -0.5, float(max(h, w))
    x_lo, x_hi, y_lo, y_hi = u.min() - 0.5, u.max() + 0.5, v.min() - 0.5, v.max() + 0.5
    side = max(x_hi - x_lo, y_hi - y_lo) * (1 + 2 * margin)
    return (x_lo + x_hi - side) / 2, (y_lo + y_hi - side) / 2, float(side)


def resample(image: np.ndarray, x0: float, y0: float, side: float, size: int, nearest: bool) -> np.ndarray:
    """The window resampled to size x size: nearest pixel (depth, mask) or 2x2 supersampled
    bilinear (colour); zero outside the image."""
    h, w = image.shape[:2]
    step = side / size
    img = image.astype(np.float64)
    if img.ndim == 2:
        img = img[:, :, None]

    def sample(offsets):
        acc = 0.0
        for oy in offsets:
            for ox in offsets:
                ys = y0 + (np.arange(size) + oy) * step
                xs = x0 + (np.arange(size) + ox) * step
                if nearest:
                    yi, xi = np.rint(ys).astype(int), np.rint(xs).astype(int)
                    ok = (yi >= 0) & (yi < h), (xi >= 0) & (xi < w)
                    val = img[np.clip(yi, 0, h - 1)][:, np.clip(xi, 0, w - 1)]
                    acc = acc + val * (ok[0][:, None] & ok[1][None, :])[:, :, None]
                    continue
                yf, xf = np.floor(ys).astype(int), np.floor(xs).astype(int)
                wy, wx = ys - yf, xs - xf
                val = 0.0
                for dy, fy in ((0, 1 - wy), (1, wy)):
                    for dx, fx in ((0, 1 - wx), (1, wx)):
                        yy, xx = yf + dy, xf + dx
                        ok = ((yy >= 0) & (yy < h))[:, None] & ((xx >= 0) & (xx < w))[None, :]
                        val = val + img[np.clip(yy, 0, h - 1)][:, np.clip(xx, 0, w - 1)] * (
                            fy[:, None] * fx[None, :] * ok)[:, :, None]
                acc = acc + val
        return acc / len(offsets) ** 2

    out = sample([0.5]) if nearest else sample([0.25, 0.75])
    return out[:, :, 0] if image.ndim == 2 else out


# ------------------------------------------------------------------------------- Blender scene

def _bpy():
    try:
        import bpy  # noqa: F401
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise SystemExit("realy_build.render needs Blender: run it with `blender -b -P realy_build/render.py -- ...`"
                         f" or install the bpy wheel (pip install bpy==5.0.1) ({exc})") from None
    return bpy


def _use_nodes(datablock) -> None:
    """Node trees are on by default from Blender 5.0 (where ``use_nodes`` is deprecated)."""
    if datablock.node_tree is None:
        datablock.use_nodes = True


def _texture_path(mesh: Mesh, mesh_path: Path, subject: str) -> Path | None:
    """The diffuse texture of an OBJ's material library (``map_Kd``), or None."""
    if not mesh.mtllib:
        return None
    mtl = mesh_path.parent / mesh.mtllib
    if not mtl.is_file():
        raise InputError(f"material library {mesh.mtllib!r} not found", mtl, subject)
    for line in mtl.read_text(errors="replace").splitlines():
        toks = line.strip().split(None, 1)
        if len(toks) == 2 and toks[0] == "map_Kd":
            tex = mtl.parent / toks[1].strip().split()[-1]
            if not tex.is_file():
                raise InputError(f"texture {toks[1].strip()!r} named in the material library not found", tex, subject)
            return tex
    return None


def _material(bpy, name: str, cfg: dict, texture: Path | None, vertex_colors: bool, subject: str):
    mat = bpy.data.materials.new(name)
    _use_nodes(mat)
    nodes, links = mat.node_tree.nodes, mat.node_tree.links
    bsdf = next(n for n in nodes if n.type == "BSDF_PRINCIPLED")
    bsdf.inputs["Roughness"].default_value = cfg["material"]["roughness"]
    if texture is not None:
        try:
            image = bpy.data.images.load(str(texture))
            ok = image.size[0] > 0 and image.size[1] > 0
        except RuntimeError as exc:
            raise InputError(f"cannot read the texture image ({' '.join(str(exc).split())})", texture, subject) from None
        if not ok:
            raise InputError("cannot read the texture image (no pixels)", texture, subject)
        node = nodes.new("ShaderNodeTexImage")
        node.image = image
        links.new(node.outputs["Color"], bsdf.inputs["Base Color"])
    elif vertex_colors:
        node = nodes.new("ShaderNodeVertexColor")
        node.layer_name = "Col"
        links.new(node.outputs["Color"], bsdf.inputs["Base Color"])
    else:
        bsdf.inputs["Base Color"].default_value = (*cfg["material"]["skin_color"], 1.0)
    return mat


def _emission_material(bpy, name: str, rgb, strength: float = 1.0):
    mat = bpy.data.materials.new(name)
    _use_nodes(mat)
    nodes = mat.node_tree.nodes
    for n in list(nodes):
        if n.type != "OUTPUT_MATERIAL":
            nodes.remove(n)
    em = nodes.new("ShaderNodeEmission")
    em.inputs["Color"].default_value = (*rgb, 1.0)
    em.inputs["Strength"].default_value = strength
    out = next(n for n in nodes if n.type == "OUTPUT_MATERIAL")
    mat.node_tree.links.new(em.outputs["Emission"], out.inputs["Surface"])
    return mat


def _add_mesh_object(bpy, name: str, mesh: Mesh, material):
    me = bpy.data.meshes.new(name)
    me.from_pydata(mesh.vertices.tolist(), [], mesh.faces.tolist())
    if mesh.uv is not None and mesh.face_uv is not None:
        layer = me.uv_layers.new(name="UVMap")
        layer.data.foreach_set("uv", mesh.uv[mesh.face_uv].reshape(-1).astype(np.float32))
    if mesh.vertex_colors is not None:
        attr = me.color_attributes.new("Col", "FLOAT_COLOR", "POINT")
        rgba = np.hstack([mesh.vertex_colors, np.ones((mesh.n_vertices, 1))]).astype(np.float32)
        attr.data.foreach_set("color", rgba.reshape(-1))
    if hasattr(me, "shade_smooth"):
        me.shade_smooth()
    else:  # Blender < 4.1
        me.polygons.foreach_set("use_smooth", np.ones(len(me.polygons), dtype=bool))
    me.validate()
    me.materials.append(material)
    obj = bpy.data.objects.new(name, me)
    bpy.context.scene.collection.objects.link(obj)
    return obj


def _set_camera(bpy, cam_obj, camera: Camera) -> Camera:
    """Set the Blender camera; returns the camera as Blender holds it (float32 parameters)."""
    b = camera.blender_intrinsics()
    data = cam_obj.data
    data.type = "PERSP"
    data.sensor_fit = b["sensor_fit"]
    data.sensor_width = b["sensor_width"]
    data.lens = b["lens"]
    data.shift_x, data.shift_y = b["shift_x"], b["shift_y"]
    location, quaternion = camera.blender_pose()
    cam_obj.rotation_mode = "QUATERNION"
    cam_obj.location = location.tolist()
    cam_obj.rotation_quaternion = quaternion.tolist()
    cam_obj.scale = (1.0, 1.0, 1.0)
    scene = bpy.context.scene
    scene.render.resolution_x, scene.render.resolution_y = camera.width, camera.height
    scene.render.resolution_percentage = 100
    scene.render.pixel_aspect_x = scene.render.pixel_aspect_y = 1.0
    return blender_camera(cam_obj)


def blender_camera(cam_obj) -> Camera:
    """Read K, R, t back from a Blender camera object (the scene's resolution)."""
    import bpy

    r = bpy.context.scene.render
    d = cam_obj.data
    if cam_obj.rotation_mode != "QUATERNION" or tuple(cam_obj.scale) != (1.0, 1.0, 1.0) or cam_obj.parent:
        raise ValueError("the camera must use a quaternion rotation, unit scale and no parent")
    return Camera.from_blender(d.lens, d.sensor_width, d.shift_x, d.shift_y, r.resolution_x, r.resolution_y,
                               tuple(cam_obj.location), tuple(cam_obj.rotation_quaternion))


def _set_lights(bpy, lights: list[dict], old: list):
    from mathutils import Vector

    for obj in old:
        data = obj.data
        bpy.data.objects.remove(obj)
        bpy.data.lights.remove(data)
    made = []
    for i, L in enumerate(lights):
        data = bpy.data.lights.new(f"light_{i}", L["type"])
        if L["type"] == "SUN":
            data.energy = L["strength"]
        else:
            data.energy = L["power_W"]
        if L["type"] == "AREA":
            data.shape = "DISK"
            data.size = max(L["size"], 1e-6)
        elif L["type"] == "POINT":
            data.shadow_soft_size = L["size"] / 2
        obj = bpy.data.objects.new(f"light_{i}", data)
        obj.location = Vector(L["position"])
        direction = Vector(L["target"]) - Vector(L["position"])
        obj.rotation_euler = direction.to_track_quat("-Z", "Y").to_euler()
        bpy.context.scene.collection.objects.link(obj)
        made.append(obj)
    return made


def _configure(bpy, cfg: dict, warn) -> bool:
    """Cycles on the CPU with the config's sampler; returns whether denoising is on."""
    scene = bpy.context.scene
    scene.render.engine = "CYCLES"
    cyc, c = scene.cycles, cfg["cycles"]
    cyc.device = "CPU"
    cyc.samples = c["samples"]
    cyc.use_adaptive_sampling = c["adaptive_sampling"]
    cyc.adaptive_threshold = c["adaptive_threshold"]
    cyc.adaptive_min_samples = c["adaptive_min_samples"]
    cyc.max_bounces = c["max_bounces"]
    cyc.diffuse_bounces = c["diffuse_bounces"]
    cyc.glossy_bounces = c["glossy_bounces"]
    cyc.transmission_bounces = c["transmission_bounces"]
    cyc.transparent_max_bounces = c["transparent_max_bounces"]
    cyc.caustics_reflective = cyc.caustics_refractive = c["caustics"]
    cyc.seed = c["seed"]
    cyc.use_animated_seed = False
    cyc.use_auto_tile = True
    cyc.tile_size = c["tile_size"]
    scene.render.threads_mode = "FIXED" if c["threads"] else "AUTO"
    if c["threads"]:
        scene.render.threads = c["threads"]
    scene.render.use_persistent_data = c["persistent_data"]
    scene.render.film_transparent = False
    scene.render.dither_intensity = 0.0
    for prop in scene.render.bl_rna.properties:  # no date, time or file name in the images' metadata
        if prop.identifier.startswith("use_stamp") and not prop.is_readonly:
            setattr(scene.render, prop.identifier, False)  # (Cycles' own statistics remain: see below)
    scene.view_settings.view_transform = "Standard"
    scene.view_settings.look = "None"
    scene.view_settings.exposure = 0.0
    scene.view_settings.gamma = 1.0
    world = bpy.data.worlds.new("black")
    _use_nodes(world)
    bg = next(n for n in world.node_tree.nodes if n.type == "BACKGROUND")
    bg.inputs["Color"].default_value = (0.0, 0.0, 0.0, 1.0)
    bg.inputs["Strength"].default_value = 0.0
    scene.world = world
    bpy.context.view_layer.use_pass_z = True
    denoise = False
    cyc.use_denoising = False
    if c["denoise"]:
        try:
            cyc.use_denoising = True
            cyc.denoiser = "OPENIMAGEDENOISE"
            denoise = True
        except (TypeError, AttributeError):
            cyc.use_denoising = False
            warn("this Blender has no OpenImageDenoise: rendering without denoising")
    if denoise:
        cyc.denoising_prefilter = c["denoise_prefilter"]
        cyc.denoising_input_passes = c["denoise_passes"]
        if hasattr(cyc, "denoising_quality"):  # Blender 4.1+
            cyc.denoising_quality = c["denoise_quality"]
        elif c["denoise_quality"] != "HIGH":
            warn(f"this Blender has no denoising quality setting: cycles.denoise_quality = "
                 f"{c['denoise_quality']} ignored (HIGH)")
    return denoise


def _image_format(scene, fmt: str):
    s = scene.render.image_settings
    if hasattr(s, "media_type"):  # Blender 5.0: the media type comes first
        s.media_type = "MULTI_LAYER_IMAGE" if fmt == "OPEN_EXR_MULTILAYER" else "IMAGE"
    s.file_format = fmt
    if fmt == "PNG":
        s.color_mode, s.color_depth, s.compression = "RGB", "8", 15
    else:
        s.color_depth, s.exr_codec = "32", "NONE"


def _render_depth(bpy, scene, path: Path) -> np.ndarray:
    """One sample through pixel centres with the Z pass, read back from a multilayer EXR."""
    cyc = scene.cycles
    keep = (cyc.samples, cyc.use_adaptive_sampling, cyc.use_denoising, cyc.filter_width)
    cyc.samples, cyc.use_adaptive_sampling, cyc.use_denoising, cyc.filter_width = 1, False, False, 0.01
    _image_format(scene, "OPEN_EXR_MULTILAYER")
    scene.render.filepath = str(path)
    try:
        bpy.ops.render.render(write_still=True)
    finally:
        cyc.samples, cyc.use_adaptive_sampling, cyc.use_denoising, cyc.filter_width = keep
    channels = exr.read_exr(path)
    path.unlink()
    z = next((v for k, v in channels.items() if k == "Z" or k.endswith("Depth.Z")), None)
    if z is None:
        raise RuntimeError(f"no depth channel in Blender's EXR (channels: {sorted(channels)})")
    z = np.asarray(z, dtype=np.float32)
    return np.where(np.isfinite(z) & (z < BACKGROUND_Z), z, 0.0).astype(np.float32)


def _new_scene(bpy, cfg: dict, mesh: Mesh, texture: Path | None, vertex_colors: bool, subject: str, warn):
    """A fresh Cycles scene with the mesh and a camera: (scene, camera object, denoising on)."""
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    denoise = _configure(bpy, cfg, warn)
    _add_mesh_object(bpy, "scan", mesh, _material(bpy, "skin", cfg, texture, vertex_colors, subject))
    cam_obj = bpy.data.objects.new("camera", bpy.data.cameras.new("camera"))
    scene.collection.objects.link(cam_obj)
    scene.camera = cam_obj
    return scene, cam_obj, denoise


def _set_clipping(cam_obj, dist: float, extent: float) -> None:
    """Clip planes around a mesh of size ``extent`` seen from ``dist``."""
    cam_obj.data.clip_start = max(dist - extent * 2, dist * 0.01)
    cam_obj.data.clip_end = dist + extent * 4


def render_subject(mesh_path: str | Path, out_dir: str | Path, config: dict | str = "realy", seed: int = 0, *,
                   subject: str | None = None, markers: list[tuple] | None = None, quiet: bool = False) -> dict:
    """Render every view of one mesh in the running Blender session; returns the manifest.

    ``markers``: optional (xyz, radius, rgb) emissive spheres added to the scene (the projection
    test places them on the surface). The output folder is replaced as a whole, at the end.
    """
    bpy = _bpy()
    mesh_path, out_dir = Path(mesh_path), Path(out_dir)
    subject = subject or mesh_path.stem
    cfg = load_config(config) if isinstance(config, (str, Path)) else config

    def warn(msg):
        print(f"realy-render: warning: subject {subject}: {msg}", file=sys.stderr)

    if mesh_path.suffix.lower() not in (".obj", ".ply"):
        raise InputError("unsupported mesh format (OBJ or PLY)", mesh_path, subject)
    mesh = read_mesh(mesh_path, subject)
    if mesh.n_vertices == 0 or mesh.n_faces == 0:
        raise InputError("the mesh is empty", mesh_path, subject)
    if not np.isfinite(mesh.vertices).all():
        raise InputError("non-finite vertex coordinates", mesh_path, subject)
    texture = _texture_path(mesh, mesh_path, subject) if mesh_path.suffix.lower() == ".obj" else None
    if texture is not None and mesh.face_uv is None:
        raise InputError("the material has a texture but the mesh has no UV coordinates", mesh_path, subject)
    if texture is None and mesh.vertex_colors is None:
        warn("no texture or vertex colours: rendering with a plain skin-like material")
    views = plan_views(mesh, cfg, seed)

    scene, cam_obj, denoise = _new_scene(bpy, cfg, mesh, texture, mesh.vertex_colors is not None, subject, warn)
    for i, (xyz, radius, rgb) in enumerate(markers or []):
        bpy.ops.mesh.primitive_uv_sphere_add(segments=24, ring_count=12, radius=radius, location=tuple(xyz))
        marker = bpy.context.active_object
        marker.data.materials.append(_emission_material(bpy, f"marker_{i}", rgb, 4.0))
        for ray in ("diffuse", "glossy", "transmission", "volume_scatter", "shadow"):
            setattr(marker, f"visible_{ray}", False)  # seen by the camera only: no glow, no shadow
    _set_clipping(cam_obj, float(np.linalg.norm(views[0]["camera"].centre - views[0]["target"])),
                  float(np.ptp(mesh.vertices, axis=0).max()))

    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_dir.parent / f".{out_dir.name}.partial-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    lights: list = []
    unit_mm = cfg["output"]["mesh_unit_mm"]
    common = {"subject": subject, "mesh": str(mesh_path.resolve()), "config": cfg["name"], "seed": seed,
              "blender": bpy.app.version_string, "units": {"mesh_unit_mm": unit_mm, "depth": "mesh units",
                                                              "scene": "Blender units = mesh units"},
              "conventions": CONVENTIONS, "cycles": {**cfg["cycles"], "denoise": denoise}}
    records = []
    try:
        t_all = time.perf_counter()
        size, margin = cfg["output"]["crop_size"], cfg["output"]["crop_margin"]
        crops = []
        for k, view in enumerate(views):
            t0 = time.perf_counter()
            cam = _set_camera(bpy, cam_obj, view["camera"])  # as Blender holds it
            lights = _set_lights(bpy, view["lights"], lights)
            name = view["name"]
            _image_format(scene, "PNG")
            scene.render.filepath = str(tmp / f"{name}_blender.png")
            bpy.ops.render.render(write_still=True)
            # re-encoded without Blender's metadata (render times, dates): identical files per seed
            rgb = png.read_png(tmp / f"{name}_blender.png")
            (tmp / f"{name}_blender.png").unlink()
            depth = _render_depth(bpy, scene, tmp / f"{name}_z.exr")
            files = _write_view(tmp, name, cam, depth, view, common, rgb)
            records.append({"name": name, "kind": view["kind"], "angle_from_frontal_deg": view["angle_deg"],
                            **files, **{k2: v for k2, v in cam.to_json().items() if k2 != "conventions"},
                            "seconds": round(time.perf_counter() - t0, 2)})
            if size:  # the crop's depth is rendered through the crop's own camera: exact, not resampled
                x0, y0, side = crop_window(depth > 0, margin)
                crop_cam = _set_camera(bpy, cam_obj, cam.cropped(x0, y0, side, size))
                crops.append((crop_cam, (x0, y0, side), _render_depth(bpy, scene, tmp / f"{name}_crop_z.exr")))
            if not quiet:
                print(f"realy-render: {subject}: {name} ({k + 1}/{len(views)}) {records[-1]['seconds']:.1f} s",
                      file=sys.stderr, flush=True)
        manifest = {**common, "views": records, "seconds": round(time.perf_counter() - t_all, 2)}
        if size:
            manifest["crop"] = f"crop{size}/views.json"
            _write_crops(tmp, tmp / f"crop{size}", records, crops, common)
        (tmp / "views.json").write_text(json.dumps(manifest, indent=1))
        if out_dir.exists():
            old = out_dir.parent / f".{out_dir.name}.old-{os.getpid()}"
            out_dir.rename(old)
            tmp.rename(out_dir)
            shutil.rmtree(old, ignore_errors=True)
        else:
            tmp.rename(out_dir)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return manifest


class PreviewScene:
    """One Blender scene holding a mesh, rendered through any number of cameras in one session.

    The alignment stage's loop (render a frontal image, detect landmarks, re-solve) moves the
    camera, never the mesh: the scan is loaded once. The lights follow the camera (the config's
    ``light_preset``, default "soft", without jitter), so every image is lit the same way relative
    to the view. ``shaded=True`` ignores the texture (the plain skin material). Images come back
    as (H, W, 3) uint8 sRGB arrays; nothing is left on disk.
    """

    def __init__(self, mesh: Mesh, mesh_path: str | Path | None, cfg: dict | str = "preview", *,
                 shaded: bool = False, subject: str | None = None, light_preset: str = "soft", warn=None):
        self.bpy = bpy = _bpy()
        self.cfg = load_config(cfg) if isinstance(cfg, (str, Path)) else cfg
        self.subject = subject or (Path(mesh_path).stem if mesh_path else "mesh")
        self.warn = warn or (lambda msg: print(f"realy-render: warning: subject {self.subject}: {msg}",
                                               file=sys.stderr))
        if light_preset not in self.cfg["light_presets"]:
            raise InputError(f"unknown light preset {light_preset!r}", self.cfg.get("source"), self.subject)
        self.preset = self.cfg["light_presets"][light_preset]
        texture = None
        if not shaded and mesh_path is not None and Path(mesh_path).suffix.lower() == ".obj":
            texture = _texture_path(mesh, Path(mesh_path), self.subject)
        self.scene, self.cam_obj, _ = _new_scene(bpy, self.cfg, mesh, texture,
                                                 mesh.vertex_colors is not None and not shaded, self.subject, self.warn)
        v = mesh.vertices
        self.centre = (v.min(axis=0) + v.max(axis=0)) / 2
        self.extent = float(np.ptp(v, axis=0).max())
        self.lights: list = []
        self.renders = 0
        self.render_seconds = 0.0
        self._tmp = Path(os.environ.get("TMPDIR", "/tmp")) / f".realy-preview-{os.getpid()}-{id(self)}"

    def render(self, camera: Camera, samples: int | None = None, denoise: bool | None = None) -> np.ndarray:
        """The image through ``camera``; ``samples`` / ``denoise`` override the config for this image."""
        t0 = time.perf_counter()
        bpy, scene = self.bpy, self.scene
        cyc = scene.cycles
        keep = (cyc.samples, cyc.use_denoising)
        if samples is not None:
            cyc.samples = int(samples)
        if denoise is not None:
            cyc.use_denoising = bool(denoise) and keep[1]
        cam = _set_camera(bpy, self.cam_obj, camera)
        _set_clipping(self.cam_obj, float(np.linalg.norm(cam.centre - self.centre)), self.extent)
        lcfg = {"direction_jitter_deg": 0.0, "power_jitter": 0.0}
        rng = np.random.default_rng(0)
        self.lights = _set_lights(bpy, _light_setup(rng, "preview", self.preset, cam, self.centre, lcfg), self.lights)
        _image_format(scene, "PNG")
        self._tmp.mkdir(parents=True, exist_ok=True)
        path = self._tmp / "frame.png"
        scene.render.filepath = str(path)
        try:
            bpy.ops.render.render(write_still=True)
            rgb = png.read_png(path)
        finally:
            path.unlink(missing_ok=True)
            cyc.samples, cyc.use_denoising = keep
        self.renders += 1
        self.render_seconds += time.perf_counter() - t0
        return rgb[..., :3] if rgb.ndim == 3 else np.repeat(rgb[..., None], 3, axis=2)

    def close(self) -> None:
        shutil.rmtree(self._tmp, ignore_errors=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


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


# ------------------------------------------------------------------------------------------ CLI

def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="realy_build/render.py",
        description="Render a scan's views for a REALY-style benchmark: one frontal and N random views (RGB PNG, "
                    "planar depth EXR, mask, OpenCV K/R/t camera JSON, light set-up) with Cycles on the CPU, "
                    "plus a cropped set. Run with `blender -b -P realy_build/render.py -- ARGS` or "
                    "`python -m realy_build.render ARGS` (bpy wheel).")
    ap.add_argument("--mesh", required=True, type=Path, help="OBJ (with MTL + texture), PLY (vertex colours) or plain mesh")
    ap.add_argument("--config", default="realy", help="preset name in render_configs/ (realy, preview) or a TOML path")
    ap.add_argument("--out", required=True, type=Path, help="output folder (replaced as a whole when done)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the random views and lights (default 0)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="override a config key, TOML syntax, e.g. --set cycles.samples=16 (repeatable)")
    ap.add_argument("--subject", default=None, help="subject name for messages and the manifest (default: mesh stem)")
    ap.add_argument("--quiet", action="store_true", help="no per-view progress lines")
    return ap


def main(argv: list[str] | None = None) -> int:
    if argv is None:
        argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
    args = build_parser().parse_args(argv)
    try:
        cfg = load_config(args.config, args.overrides)
        manifest = render_subject(args.mesh, args.out, cfg, args.seed, subject=args.subject, quiet=args.quiet)
    except InputError as exc:
        print(f"realy-render: error: {exc.line()}", file=sys.stderr)
        return 2
    if not args.quiet:
        print(f"realy-render: {len(manifest['views'])} views of {manifest['subject']} in {manifest['seconds']:.1f} s"
              f" -> {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    code = main()
    sys.stdout.flush()
    sys.stderr.flush()
    if code:
        sys.exit(code)
