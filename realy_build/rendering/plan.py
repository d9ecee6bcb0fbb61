"""Planning a scan's views without Blender: every check of the inputs and the output folder
(:func:`prepare_render`, before any scene work), the frontal camera of the distance rule, the
seeded random views and their lights, and the crop window. numpy only: this module runs inside
Blender's own Python."""

from __future__ import annotations

import json
import logging
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..core.camera import Camera, fit_camera, intrinsics, orbit, sample_view_rotations
from ..core.errors import InputError, UsageError
from ..core.fileio import OUTPUT_MARKER, replaceable_problem
from ..core.guard import check_id, check_input_file, check_number, check_output_dir
from ..core.mesh import Mesh, read_mesh
from ..core.obj import material_maps
from ..core.transforms import rotation_angle_deg
from ..render_config import check_camera, load_config

log = logging.getLogger(__name__)

#: The command whose output folders ``render_subject`` writes (the ``.realy-output`` marker).
OWNER = "realy-render"
MAX_SEED = 2 ** 64 - 1


@dataclass
class RenderJob:
    """A render whose inputs and output folder were all checked: what :func:`render_subject` needs."""

    mesh_path: Path
    out_dir: Path
    cfg: dict
    seed: int
    subject: str
    mesh: Mesh
    texture: Path | None
    inputs: list[Path] = field(default_factory=list)  # every file read: mesh, MTL, images, configs


def texture_path(mesh: Mesh, mesh_path: Path, subject: str | None) -> Path | None:
    """The diffuse texture of an OBJ's material library (``map_Kd``), or None."""
    return _material_files(mesh, mesh_path, subject)[1]


def _material_files(mesh: Mesh, mesh_path: Path, subject: str | None) -> tuple[list[Path], Path | None]:
    """(the MTL and every image its ``map_*`` lines name that exists, the ``map_Kd`` texture)."""
    if not mesh.mtllib:
        return [], None
    mtl = check_input_file(mesh_path.parent / mesh.mtllib, "material library", subject,
                           missing=f"material library {mesh.mtllib!r} not found")
    maps = material_maps(mtl)
    files = [mtl] + [mtl.parent / name for kind, name in maps.items() if kind != "map_kd"
                     and os.path.isfile(mtl.parent / name)]
    name = maps.get("map_kd")
    if name is None:
        return files, None
    tex = check_input_file(mtl.parent / name, "texture", subject,
                           missing=f"texture {name!r} named in the material library not found")
    return files + [tex], tex


def _subject_id(subject: str | None, mesh_path: Path) -> str:
    """``--subject`` (a plain name) or the mesh file's stem; it names the subject in every message
    and in views.json, where later stages may use it as a file name."""
    if subject is not None:
        return check_id(subject, "--subject")
    try:
        return check_id(mesh_path.stem, "subject id (the mesh file's name)", mesh_path, usage=False)
    except InputError as exc:
        raise InputError(f"{exc.problem}; name the subject with --subject", mesh_path) from None


def is_previous_output(folder: Path) -> bool:
    """Whether ``folder`` is a render written before output folders carried the marker: a
    ``views.json`` of this command and nothing but the files it writes. Only then may it be replaced."""
    try:
        names = os.listdir(folder)
        doc = json.loads((folder / "views.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    if not (isinstance(doc, dict) and isinstance(doc.get("views"), list) and "made_by" in doc and "subject" in doc):
        return False
    for name in names:
        path = folder / name
        if name in ("views.json", OUTPUT_MARKER) and path.is_file() and not path.is_symlink():
            continue
        if name.startswith("view_") and path.is_file() and not path.is_symlink() and \
                name.endswith(("_rgb.png", "_depth.exr", "_mask.png", "_camera.json", "_light.json")):
            continue
        if name.startswith("crop") and name[4:].isdigit() and path.is_dir() and not path.is_symlink():
            continue
        return False
    return True


def check_output(out_dir: Path, inputs: list[Path], flag: str = "--out") -> None:
    """Refuse, before any work, an output folder that is a file, that equals or contains one of
    the inputs (also through symbolic links), that cannot be written, or that holds anything but an
    earlier output of this command (replacing it would delete that)."""
    check_output_dir(out_dir, flag, inputs=inputs)  # symbolic links followed too
    problem = replaceable_problem(out_dir, OWNER)
    if problem is not None and is_previous_output(out_dir):
        (out_dir / OUTPUT_MARKER).write_text(OWNER + "\n", encoding="utf-8")  # an output of an earlier version
        problem = None
    if problem is not None:
        raise UsageError(f"{flag} {problem}", out_dir)


def prepare_render(mesh_path: str | Path, out_dir: str | Path, config: dict | str | Path = "realy", seed: int = 0, *,
                   subject: str | None = None, out_flag: str = "--out") -> RenderJob:
    """Every check of a render, before any Blender work: the seed, the config (with the camera
    checks that need the image size), the subject id, the mesh (a regular file, OBJ or PLY, not
    empty, finite, of some extent), its material library and textures, and the output folder
    (:func:`check_output`). Raises a one-line :class:`UsageError` (arguments) or
    :class:`InputError` (the mesh and its files)."""
    mesh_path, out_dir = Path(mesh_path), Path(out_dir)
    seed = check_number(seed, "--seed", minimum=0, maximum=MAX_SEED, integer=True)
    cfg = load_config(config) if isinstance(config, (str, Path)) else config
    check_camera(cfg)
    subject = _subject_id(subject, mesh_path)
    check_input_file(mesh_path, "mesh", subject)
    if mesh_path.suffix.lower() not in (".obj", ".ply"):
        raise InputError(f"unsupported mesh format {mesh_path.suffix or '(no extension)'!r}: OBJ or PLY",
                         mesh_path, subject)
    mesh = read_mesh(mesh_path, subject)  # refuses no vertices, no faces, NaN or infinite coordinates
    if not float(np.ptp(mesh.vertices[np.unique(mesh.faces)], axis=0).max()) > 0:
        raise InputError("the mesh has no extent: every face's vertices are at one point", mesh_path, subject)
    files, texture = ([], None)
    if mesh_path.suffix.lower() == ".obj":
        files, texture = _material_files(mesh, mesh_path, subject)
    if texture is not None and mesh.face_uv is None:
        raise InputError("the material has a texture but the mesh has no UV coordinates", mesh_path, subject)
    inputs = [mesh_path, *files, *[Path(p) for p in getattr(cfg, "files", ())]]
    check_output(out_dir, inputs, out_flag)
    return RenderJob(mesh_path, out_dir, cfg, seed, subject, mesh, texture, inputs)


BACKGROUND_Z = 1e9  # Cycles writes 1e10 where no surface is hit


def frontal_camera(vertices: np.ndarray, cfg: dict) -> tuple[Camera, np.ndarray]:
    """The frontal camera of the distance rule and the point it looks at (bounding-box centre)."""
    cam_cfg, img = cfg["camera"], cfg["image"]
    check_camera(cfg)
    K = intrinsics(cam_cfg["fx"], cam_cfg["fy"], cam_cfg["cx"], cam_cfg["cy"])
    fwd, up = np.asarray(cam_cfg["forward"], dtype=np.float64), np.asarray(cam_cfg["up"], dtype=np.float64)
    return fit_camera(vertices, K, img["width"], img["height"], fwd, up, cam_cfg["fill"])


def light_setup(rng, preset_name: str, preset: dict, cam: Camera, target: np.ndarray, lcfg: dict) -> list[dict]:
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
                    "size": float(light["size"] * dist),
                    "power_W" if light["type"] != "SUN" else "strength": float(power)})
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
        lights = light_setup(rng, name, cfg["light_presets"][name], cam, target, cfg["lights"])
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
