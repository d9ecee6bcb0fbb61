"""The Blender scene (bpy): the mesh with its material, cameras set from OpenCV K, R, t and read
back, lights, Cycles settings, depth from the Z pass, and :class:`PreviewScene` for many renders
of one mesh."""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import threading
import time
from pathlib import Path

import numpy as np

from ..core import exr, png
from ..core.camera import Camera
from ..core.errors import InputError
from ..core.mesh import Mesh
from ..render_config import load_config
from .plan import BACKGROUND_Z, light_setup, texture_path

log = logging.getLogger(__name__)

__all__ = ["IN_CYCLES", "PENDING_SIGNALS", "PreviewScene", "blender_camera", "cycles_render", "new_scene",
           "render_depth", "set_camera", "set_lights", "texture_path"]

#: Set while the main thread is inside a Cycles render (``bpy.ops.render.render``): no Python
#: signal handler can run until the render returns (seconds to minutes), so the command line's
#: SIGTERM watcher acts for it (see :mod:`realy_build.rendering.cli`).
IN_CYCLES = threading.Event()
#: Signals that arrived during a render. Cycles' render engine is Python code that Blender calls:
#: a signal handler's exception raised there (SIGTERM's ``Terminated``, Ctrl-C's
#: ``KeyboardInterrupt``) is printed and swallowed by Blender, and the command would go on as if
#: nothing happened (and exit 0). :func:`cycles_render` records them and raises them again.
PENDING_SIGNALS: list[int] = []
_STOP_SIGNALS = ("SIGTERM", "SIGHUP", "SIGINT")


def _raise_pending() -> None:
    if PENDING_SIGNALS:
        import signal

        from ..core.console import Terminated

        signum = PENDING_SIGNALS[0]
        PENDING_SIGNALS.clear()
        if signum == signal.SIGINT:
            raise KeyboardInterrupt
        raise Terminated(signum)


@contextlib.contextmanager
def _signals_recorded():
    """While the block runs, the Python handlers of SIGTERM, SIGHUP and SIGINT also record their
    signal in :data:`PENDING_SIGNALS` (main thread only: elsewhere there are no handlers to wrap)."""
    import signal

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    saved = []
    for name in _STOP_SIGNALS:
        sig = getattr(signal, name, None)
        handler = signal.getsignal(sig) if sig is not None else None
        if callable(handler):
            def record(signum, frame, _handler=handler):
                PENDING_SIGNALS.append(signum)
                _handler(signum, frame)
            signal.signal(sig, record)
            saved.append((sig, handler))
    try:
        yield
    except BaseException:  # the signal's own exception (or another): nothing is pending any more
        PENDING_SIGNALS.clear()
        raise
    finally:
        for sig, handler in saved:
            signal.signal(sig, handler)


def cycles_render(bpy, path: str | Path) -> None:
    """``bpy.ops.render.render(write_still=True)`` to ``path``, marked in :data:`IN_CYCLES`; a
    signal that arrives meanwhile is raised here when the render returns (see
    :data:`PENDING_SIGNALS`). A render that wrote no file is an error here, not a missing image
    later (Blender's own Ctrl-C handler, in the ``blender`` binary, skips writing the image but
    reports success)."""
    _raise_pending()
    bpy.context.scene.render.filepath = str(path)
    with _signals_recorded():
        IN_CYCLES.set()
        try:
            bpy.ops.render.render(write_still=True)
        finally:
            IN_CYCLES.clear()
    _raise_pending()
    if not Path(path).is_file():
        raise RuntimeError(f"Blender rendered but wrote no image {Path(path).name} (was it interrupted, or is the "
                           "disk full?)")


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
            raise InputError(f"cannot read the texture image ({' '.join(str(exc).split())})",
                             texture, subject) from None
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


def emission_material(bpy, name: str, rgb, strength: float = 1.0):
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


def set_camera(bpy, cam_obj, camera: Camera) -> Camera:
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


def set_lights(bpy, lights: list[dict], old: list):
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


def _configure(bpy, cfg: dict, warn) -> dict:
    """Cycles on the CPU with the config's sampler; returns what the sampler does, for views.json:
    ``{"denoise": on}``, and when denoising was asked for but this Blender has no OpenImageDenoise
    (Debian's 3.4), the samples rendered instead (``cycles.without_denoiser``, the count measured to
    keep the preset's quality without denoising) and a line saying so (also logged as a warning)."""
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
    record: dict = {"denoise": False}
    if c["denoise"]:
        try:
            cyc.use_denoising = True
            cyc.denoiser = "OPENIMAGEDENOISE"
            denoise = True
        except (TypeError, AttributeError):
            cyc.use_denoising = False
            record = _without_denoiser(bpy, cyc, c)
            warn(record["quality_fallback"])
    if denoise:
        record["denoise"] = True
        cyc.denoising_prefilter = c["denoise_prefilter"]
        cyc.denoising_input_passes = c["denoise_passes"]
        if hasattr(cyc, "denoising_quality"):  # Blender 4.1+
            cyc.denoising_quality = c["denoise_quality"]
        elif c["denoise_quality"] != "HIGH":
            warn(f"this Blender has no denoising quality setting: cycles.denoise_quality = "
                 f"{c['denoise_quality']} ignored (HIGH)")
    return record


def _without_denoiser(bpy, cyc, c: dict) -> dict:
    """The sampler of ``cycles.without_denoiser`` (never fewer samples than asked for) and its record."""
    fb = c["without_denoiser"]
    samples = max(c["samples"], fb["samples"])
    cyc.samples = samples
    cyc.use_adaptive_sampling = fb["adaptive_sampling"]
    cyc.adaptive_threshold = fb["adaptive_threshold"]
    adaptive = f"adaptive {fb['adaptive_threshold']:g}" if fb["adaptive_sampling"] else "no adaptive sampling"
    line = (f"this Blender ({bpy.app.version_string}) has no OpenImageDenoise: rendering {samples} samples "
            f"({adaptive}) without denoising instead of {c['samples']} denoised, to keep the preset's quality "
            "(cycles.without_denoiser)")
    return {"denoise": False, "denoiser_missing": True, "samples": samples, "samples_requested": c["samples"],
            "adaptive_sampling": fb["adaptive_sampling"], "adaptive_threshold": fb["adaptive_threshold"],
            "quality_fallback": line}


def image_format(scene, fmt: str):
    s = scene.render.image_settings
    if hasattr(s, "media_type"):  # Blender 5.0: the media type comes first
        s.media_type = "MULTI_LAYER_IMAGE" if fmt == "OPEN_EXR_MULTILAYER" else "IMAGE"
    s.file_format = fmt
    if fmt == "PNG":
        s.color_mode, s.color_depth, s.compression = "RGB", "8", 15
    else:
        s.color_depth, s.exr_codec = "32", "NONE"


def render_depth(bpy, scene, path: Path) -> np.ndarray:
    """One sample through pixel centres with the Z pass, read back from a multilayer EXR."""
    cyc = scene.cycles
    keep = (cyc.samples, cyc.use_adaptive_sampling, cyc.use_denoising, cyc.filter_width)
    cyc.samples, cyc.use_adaptive_sampling, cyc.use_denoising, cyc.filter_width = 1, False, False, 0.01
    image_format(scene, "OPEN_EXR_MULTILAYER")
    try:
        cycles_render(bpy, path)
    finally:
        cyc.samples, cyc.use_adaptive_sampling, cyc.use_denoising, cyc.filter_width = keep
    channels = exr.read_exr(path)
    path.unlink()
    z = next((v for k, v in channels.items() if k == "Z" or k.endswith("Depth.Z")), None)
    if z is None:
        raise RuntimeError(f"no depth channel in Blender's EXR (channels: {sorted(channels)})")
    z = np.asarray(z, dtype=np.float32)
    return np.where(np.isfinite(z) & (z < BACKGROUND_Z), z, 0.0).astype(np.float32)


def new_scene(bpy, cfg: dict, mesh: Mesh, texture: Path | None, vertex_colors: bool, subject: str, warn):
    """A fresh Cycles scene with the mesh and a camera: (scene, camera object, the sampler's record
    of :func:`_configure`)."""
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    sampler = _configure(bpy, cfg, warn)
    _add_mesh_object(bpy, "scan", mesh, _material(bpy, "skin", cfg, texture, vertex_colors, subject))
    cam_obj = bpy.data.objects.new("camera", bpy.data.cameras.new("camera"))
    scene.collection.objects.link(cam_obj)
    scene.camera = cam_obj
    return scene, cam_obj, sampler


def set_clipping(cam_obj, dist: float, extent: float) -> None:
    """Clip planes around a mesh of size ``extent`` seen from ``dist``."""
    cam_obj.data.clip_start = max(dist - extent * 2, dist * 0.01)
    cam_obj.data.clip_end = dist + extent * 4


def _remove_stale_previews(folder: Path) -> None:
    """Frame folders that killed processes left (``.realy-preview-PID-N`` of a dead PID)."""
    from ..core.fileio import pid_alive

    with contextlib.suppress(OSError):
        for entry in os.scandir(folder):
            parts = entry.name.split("-")
            if entry.name.startswith(".realy-preview-") and len(parts) == 4 and parts[2].isdigit() \
                    and int(parts[2]) != os.getpid() and not pid_alive(int(parts[2])):
                shutil.rmtree(entry.path, ignore_errors=True)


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
        self.warn = warn or (lambda msg: log.warning("subject %s: %s", self.subject, msg))
        if light_preset not in self.cfg["light_presets"]:
            raise InputError(f"unknown light preset {light_preset!r}", self.cfg.get("source"), self.subject)
        self.preset = self.cfg["light_presets"][light_preset]
        texture = None
        if not shaded and mesh_path is not None and Path(mesh_path).suffix.lower() == ".obj":
            texture = texture_path(mesh, Path(mesh_path), self.subject)
        self.scene, self.cam_obj, _ = new_scene(bpy, self.cfg, mesh, texture,
                                                 mesh.vertex_colors is not None and not shaded, self.subject, self.warn)
        # marks the Blender session as this scene's: anything that resets it (another PreviewScene,
        # render_subject) removes the mark, and is_current() tells that this object is stale
        self._token = f"{os.getpid()}-{id(self)}-{time.perf_counter_ns()}"
        self.scene["realy_preview"] = self._token
        self._set_extent(mesh)
        self.lights: list = []
        tmp_root = Path(os.environ.get("TMPDIR", "/tmp"))
        _remove_stale_previews(tmp_root)
        self._tmp = tmp_root / f".realy-preview-{os.getpid()}-{id(self)}"

    def _set_extent(self, mesh: Mesh) -> None:
        v = mesh.vertices
        self.centre = (v.min(axis=0) + v.max(axis=0)) / 2
        self.extent = float(np.ptp(v, axis=0).max())
        self.renders = 0
        self.render_seconds = 0.0

    def is_current(self) -> bool:
        """Whether Blender still holds this scene (no reset of the session since it was made)."""
        scene = getattr(self.bpy.context, "scene", None)
        return scene is not None and scene.get("realy_preview") == self._token

    def replace_mesh(self, mesh: Mesh, mesh_path: str | Path | None, *, shaded: bool = False,
                     subject: str | None = None) -> None:
        """Swap the mesh (and its material and texture) for another, keeping the scene, its render
        settings and camera: what a new PreviewScene with the same config would render, without
        Blender's set-up. The render counters restart from 0."""
        if not self.is_current():
            raise RuntimeError("the Blender session was reset since this preview scene was made")
        bpy = self.bpy
        subject = subject or (Path(mesh_path).stem if mesh_path else "mesh")
        texture = None
        if not shaded and mesh_path is not None and Path(mesh_path).suffix.lower() == ".obj":
            texture = texture_path(mesh, Path(mesh_path), subject)
        old = bpy.data.objects.get("scan")
        if old is not None:
            data = old.data
            mats = [m for m in data.materials if m is not None]
            bpy.data.objects.remove(old)
            bpy.data.meshes.remove(data)
            for mat in mats:
                images = {n.image for n in mat.node_tree.nodes if n.type == "TEX_IMAGE" and n.image is not None}
                bpy.data.materials.remove(mat)
                for image in images:
                    if image.users == 0:
                        bpy.data.images.remove(image)
        self.subject = subject
        _add_mesh_object(bpy, "scan", mesh, _material(bpy, "skin", self.cfg, texture,
                                                      mesh.vertex_colors is not None and not shaded, subject))
        self._set_extent(mesh)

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
        cam = set_camera(bpy, self.cam_obj, camera)
        set_clipping(self.cam_obj, float(np.linalg.norm(cam.centre - self.centre)), self.extent)
        lcfg = {"direction_jitter_deg": 0.0, "power_jitter": 0.0}
        rng = np.random.default_rng(0)
        self.lights = set_lights(bpy, light_setup(rng, "preview", self.preset, cam, self.centre, lcfg), self.lights)
        image_format(scene, "PNG")
        self._tmp.mkdir(parents=True, exist_ok=True)
        path = self._tmp / "frame.png"
        try:
            cycles_render(bpy, path)
            rgb = self._read_frame(path)
        finally:
            path.unlink(missing_ok=True)
            cyc.samples, cyc.use_denoising = keep
        self.renders += 1
        self.render_seconds += time.perf_counter() - t0
        return rgb[..., :3] if rgb.ndim == 3 else np.repeat(rgb[..., None], 3, axis=2)

    @staticmethod
    def _read_frame(path: Path) -> np.ndarray:
        """Blender's PNG back as RGB(A): OpenCV's decoder when it is installed (3 ms instead of ~40 ms
        for core.png's numpy unfiltering of Blender's Paeth-filtered rows; PNG is lossless, so the
        pixels are the same), else core.png (Blender's own Python has no OpenCV)."""
        try:
            import cv2
        except ImportError:
            return png.read_png(path)
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if img is None or img.dtype != np.uint8:
            return png.read_png(path)
        if img.ndim == 3:
            img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGBA if img.shape[2] == 4 else cv2.COLOR_BGR2RGB)
        return img

    def close(self) -> None:
        shutil.rmtree(self._tmp, ignore_errors=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def render_shaded(mesh: Mesh, camera: Camera, samples: int = 8) -> np.ndarray:
    """One shaded (untextured) Cycles image of ``mesh`` through ``camera``, with the preview preset at
    the camera's size: the renderer the CLI layer hands to the evaluation's figures."""
    cfg = load_config("preview", [f"image.width={camera.width}", f"image.height={camera.height}",
                                  f"cycles.samples={samples}"])
    with PreviewScene(mesh, None, cfg, shaded=True) as scene:
        return scene.render(camera)
