"""Planning a scan's views without Blender: the frontal camera of the distance rule, the seeded
random views and their lights, and the crop window. numpy only: this module runs inside Blender's
own Python."""

from __future__ import annotations

import logging

import numpy as np

from ..core.camera import Camera, fit_camera, intrinsics, orbit, sample_view_rotations
from ..core.errors import InputError
from ..core.mesh import Mesh
from ..core.transforms import rotation_angle_deg

log = logging.getLogger(__name__)


BACKGROUND_Z = 1e9  # Cycles writes 1e10 where no surface is hit


def frontal_camera(vertices: np.ndarray, cfg: dict) -> tuple[Camera, np.ndarray]:
    """The frontal camera of the distance rule and the point it looks at (bounding-box centre)."""
    cam_cfg, img = cfg["camera"], cfg["image"]
    K = intrinsics(cam_cfg["fx"], cam_cfg["fy"], cam_cfg["cx"], cam_cfg["cy"])
    fwd, up = np.asarray(cam_cfg["forward"], dtype=np.float64), np.asarray(cam_cfg["up"], dtype=np.float64)
    if abs(fwd @ up) > 0.99 * np.linalg.norm(fwd) * np.linalg.norm(up):
        raise InputError("camera.forward and camera.up are (nearly) parallel", cfg.get("source"))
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
