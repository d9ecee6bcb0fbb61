"""Render settings as data: the TOML files in ``render_configs/``.

A config names its image size and intrinsics, the camera-distance rule, the view sampler, the
light presets and how they vary per view, the Cycles sampler and the outputs. A file may start
from another with ``extends = "realy.toml"`` (a path relative to it) and override any key. Every
key is checked: an unknown key, a value of the wrong type or out of range is an
:class:`~realy_build.core.errors.InputError` naming the file and the dotted key. Standard
library only (``tomllib``): this module runs inside Blender's Python.
"""

from __future__ import annotations

import copy
import tomllib
from pathlib import Path

from .core.errors import InputError

CONFIG_DIR = Path(__file__).resolve().parents[1] / "render_configs"

# key -> (type, check, description); the defaults live in render_configs/realy.toml.
_NUM = (int, float)
SCHEMA: dict[str, tuple] = {
    "name": (str, None, "preset name"),
    "image.width": (int, lambda v: v > 0, "image width in pixels"),
    "image.height": (int, lambda v: v > 0, "image height in pixels"),
    "camera.fx": (_NUM, lambda v: v > 0, "focal length in pixels (x)"),
    "camera.fy": (_NUM, lambda v: v > 0, "focal length in pixels (y)"),
    "camera.cx": (_NUM, None, "principal point x (OpenCV: pixel centres on integers)"),
    "camera.cy": (_NUM, None, "principal point y"),
    "camera.fill": (_NUM, lambda v: 0 < v <= 1, "fraction of the image the mesh spans in the frontal view"),
    "camera.forward": (list, lambda v: len(v) == 3 and any(v), "frontal viewing direction, mesh frame"),
    "camera.up": (list, lambda v: len(v) == 3 and any(v), "image-up direction, mesh frame"),
    "views.random": (int, lambda v: 0 <= v <= 64, "random views besides the frontal one"),
    "views.min_angle_deg": (_NUM, lambda v: v >= 0, "smallest angle of a random view from frontal"),
    "views.max_angle_deg": (_NUM, lambda v: 0 < v <= 90, "largest angle of a random view from frontal (<= 90)"),
    "views.max_roll_deg": (_NUM, lambda v: v >= 0, "largest roll about the viewing axis"),
    "lights.presets": (list, lambda v: len(v) > 0, "light presets the views draw from"),
    "lights.power_jitter": (_NUM, lambda v: 0 <= v < 1, "relative random change of each light's power"),
    "lights.direction_jitter_deg": (_NUM, lambda v: 0 <= v <= 90, "random change of each light's direction"),
    "light_presets": (dict, None, "named light set-ups"),
    "cycles.samples": (int, lambda v: v > 0, "maximum samples per pixel"),
    "cycles.adaptive_sampling": (bool, None, "stop sampling converged pixels"),
    "cycles.adaptive_threshold": (_NUM, lambda v: v >= 0, "noise threshold of adaptive sampling"),
    "cycles.adaptive_min_samples": (int, lambda v: v >= 0, "samples before adaptive sampling may stop"),
    "cycles.denoise": (bool, None, "OpenImageDenoise when the Blender has it"),
    "cycles.denoise_quality": (str, lambda v: v in ("HIGH", "BALANCED", "FAST"),
                               "OpenImageDenoise quality: HIGH, BALANCED or FAST (Blender >= 4.1; older: HIGH)"),
    "cycles.denoise_prefilter": (str, lambda v: v in ("NONE", "FAST", "ACCURATE"),
                                 "denoising of the albedo/normal guide passes: NONE, FAST or ACCURATE"),
    "cycles.denoise_passes": (str, lambda v: v in ("RGB", "RGB_ALBEDO", "RGB_ALBEDO_NORMAL"),
                              "guide passes given to the denoiser: RGB, RGB_ALBEDO or RGB_ALBEDO_NORMAL"),
    "cycles.max_bounces": (int, lambda v: v >= 0, "light path: total bounces"),
    "cycles.diffuse_bounces": (int, lambda v: v >= 0, "light path: diffuse bounces"),
    "cycles.glossy_bounces": (int, lambda v: v >= 0, "light path: glossy bounces"),
    "cycles.transmission_bounces": (int, lambda v: v >= 0, "light path: transmission bounces"),
    "cycles.transparent_max_bounces": (int, lambda v: v >= 0, "light path: transparent bounces"),
    "cycles.caustics": (bool, None, "reflective and refractive caustics"),
    "cycles.threads": (int, lambda v: v >= 0, "render threads (0: all cores)"),
    "cycles.persistent_data": (bool, None, "keep the scene (BVH, textures) between the views"),
    "cycles.tile_size": (int, lambda v: v >= 8, "render tile size in pixels"),
    "cycles.seed": (int, lambda v: v >= 0, "Cycles noise seed"),
    "material.roughness": (_NUM, lambda v: 0 <= v <= 1, "skin roughness"),
    "material.skin_color": (list, lambda v: len(v) == 3, "colour of untextured meshes (linear RGB)"),
    "output.crop_size": (int, lambda v: v >= 0, "side of the cropped set in pixels (0: none)"),
    "output.crop_margin": (_NUM, lambda v: 0 <= v < 1, "margin around the foreground in the crop"),
    "output.mm_per_unit": (_NUM, lambda v: v > 0, "millimetres per mesh unit (stated in the outputs)"),
}
#: Keys renamed since: old name -> new name (files written before are still read).
RENAMED_KEYS = {"output.mesh_unit_mm": "output.mm_per_unit"}
_LIGHT_KEYS = {"type": str, "azimuth_deg": _NUM, "elevation_deg": _NUM, "distance": _NUM, "size": _NUM,
               "energy": _NUM}
_LIGHT_TYPES = ("AREA", "POINT", "SUN")


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict) and key != "light_presets":
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


def _merge(base: dict, over: dict) -> dict:
    out = copy.deepcopy(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def _read(path: Path, seen: tuple = ()) -> dict:
    if not path.is_file():
        raise InputError("render config not found", path)
    try:
        data = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"not valid TOML ({exc})", path) from None
    parent = data.pop("extends", None)
    if parent is None:
        return data
    base_path = (path.parent / parent).resolve()
    if base_path in seen:
        raise InputError(f"'extends' loops back to {base_path.name}", path)
    return _merge(_read(base_path, seen + (path.resolve(),)), data)


def resolve(name_or_path: str | Path) -> Path:
    """A preset name (``realy``, ``preview``) or a path to a TOML file."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        return p
    q = CONFIG_DIR / f"{name_or_path}.toml"
    if not q.is_file():
        known = ", ".join(sorted(x.stem for x in CONFIG_DIR.glob("*.toml")))
        raise InputError(f"unknown render preset {str(name_or_path)!r} (known: {known})", CONFIG_DIR)
    return q


def parse_override(text: str):
    """``key=value`` with the value in TOML syntax (``cycles.samples=16``, ``camera.up=[0,1,0]``)."""
    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise InputError(f"override {text!r} is not key=value", None)
    try:
        val = tomllib.loads(f"v = {value.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        val = value.strip()  # a bare string
    return key.strip(), val


def load_config(name_or_path: str | Path = "realy", overrides: list[str] | tuple = ()) -> dict:
    """The checked configuration as a nested dict (``cfg["cycles"]["samples"]``)."""
    path = resolve(name_or_path)
    data = _read(path)
    for text in overrides:
        key, val = parse_override(text)
        node = data
        *parents, leaf = key.split(".")
        for p in parents:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise InputError(f"override key {key!r} is not a table path", path)
        node[leaf] = val
    for old_key, new_key in RENAMED_KEYS.items():
        *parents, leaf = old_key.split(".")
        node = data
        for p in parents:
            node = node.get(p) if isinstance(node, dict) else None
        if isinstance(node, dict) and leaf in node:
            node[new_key.split(".")[-1]] = node.pop(leaf)  # only user files still use the old name
    flat = _flatten(data)
    for key, value in flat.items():
        if key not in SCHEMA:
            raise InputError(f"unknown key {key!r}", path)
        typ, check, desc = SCHEMA[key]
        if typ is not bool and isinstance(value, bool) or not isinstance(value, typ):
            raise InputError(f"key {key!r} ({desc}) has the wrong type: {value!r}", path)
        if check is not None and not check(value):
            raise InputError(f"key {key!r} ({desc}) is out of range: {value!r}", path)
    missing = [k for k in SCHEMA if k not in flat]
    if missing:
        raise InputError(f"missing keys {missing}", path)
    views = data["views"]
    if views["min_angle_deg"] > views["max_angle_deg"]:
        raise InputError("key 'views.min_angle_deg' is above 'views.max_angle_deg'", path)
    presets = data["light_presets"]
    for name in data["lights"]["presets"]:
        if name not in presets:
            raise InputError(f"key 'lights.presets' names an unknown preset {name!r} (known: {sorted(presets)})",
                             path)
    for name, preset in presets.items():
        lights = preset.get("lights") if isinstance(preset, dict) else None
        if not isinstance(lights, list) or not lights:
            raise InputError(f"key 'light_presets.{name}' needs a non-empty 'lights' list", path)
        for i, light in enumerate(lights):
            where = f"light_presets.{name}.lights[{i}]"
            if set(light) != set(_LIGHT_KEYS):
                raise InputError(f"key {where!r} needs exactly the keys {sorted(_LIGHT_KEYS)}", path)
            for k, typ in _LIGHT_KEYS.items():
                if isinstance(light[k], bool) or not isinstance(light[k], typ):
                    raise InputError(f"key '{where}.{k}' has the wrong type: {light[k]!r}", path)
            if light["type"] not in _LIGHT_TYPES:
                raise InputError(f"key '{where}.type' must be one of {_LIGHT_TYPES}", path)
            if light["distance"] <= 0 or light["size"] < 0 or light["energy"] < 0:
                raise InputError(f"key {where!r} needs distance > 0, size >= 0, energy >= 0", path)
    data["source"] = str(path)
    return data
