"""Render settings as data: the TOML files in ``render_configs/``.

A config names its image size and intrinsics, the camera-distance rule, the view sampler, the
light presets and how they vary per view, the Cycles sampler and the outputs. A file may start
from another with ``extends = "realy.toml"`` (a path relative to it) and override any key;
``--set key=value`` overrides one key more. Every key is checked for its type and range (numbers
also for being finite): a problem is one :class:`~realy_build.core.errors.UsageError` line that
names the file that set the key (or the ``--set`` that did) and the dotted key, e.g.
``render_configs/realy.toml: key 'camera.cx' (principal point x) must be a finite number, got nan``.
An unknown key is refused the same way (a misspelt key would otherwise be ignored silently).
Standard library only (``tomllib``): this module runs inside Blender's Python.
"""

from __future__ import annotations

import copy
import difflib
import math
import os
import tomllib
from pathlib import Path

from .core.errors import UsageError
from .core.guard import check_input_file, check_number

CONFIG_DIR = Path(__file__).resolve().parents[1] / "render_configs"

#: Blender's limits (the hard ranges of its RNA properties, the same in 3.4 and 5.0); a value
#: outside them would be clamped by Blender without a word, so the config refuses it.
MAX_IMAGE_SIDE = 16384  # Blender takes 4..65536; beyond 16k a float frame buffer alone is > 4 GB
MIN_IMAGE_SIDE = 4
MAX_SAMPLES = 1 << 24
MAX_BOUNCES = 1024
MAX_SEED = 2 ** 31 - 1
MIN_LENS_MM = 1.0  # Blender's smallest focal length (sensor 36 mm): fx >= width / 36
SENSOR_WIDTH_MM = 36.0


class RenderConfig(dict):
    """The checked configuration, a nested dict (``cfg["cycles"]["samples"]``); ``origin`` says,
    for each dotted key, which file or ``--set`` gave its value, and ``files`` lists the TOML
    files read (the ``extends`` chain), so that later checks name the right one."""

    origin: dict[str, str]
    files: tuple[Path, ...]

    def where(self, *keys: str) -> str:
        """The file (or ``--set``) to name for a problem with ``keys``: an override first."""
        return _where(self.origin, self.get("source", ""), *keys)


# ------------------------------------------------------------------------------------ value checks
# Each check takes (value, name) and returns the value as it is used (ints for whole numbers,
# floats for numbers), or raises UsageError (without a path: load_config adds it).

def _number(minimum=None, maximum=None, *, min_open=False, max_open=False, integer=False):
    def check(value, name):
        return check_number(value, name, minimum=minimum, maximum=maximum, min_open=min_open,
                            max_open=max_open, integer=integer)
    return check


def _short(value, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[:limit - 5] + " ...]"


def _zero_or(minimum, maximum):
    """0 (none), or a whole number in [minimum, maximum]."""
    def check(value, name):
        value = check_number(value, name, minimum=0, maximum=maximum, integer=True)
        if 0 < value < minimum:
            raise UsageError(f"{name} must be 0 or in [{minimum}, {maximum}], got {value!r}")
        return value
    return check


def _bool(value, name):
    if not isinstance(value, bool):
        raise UsageError(f"{name} must be true or false, got {_short(value)}")
    return value


def _choice(*options):
    def check(value, name):
        if not isinstance(value, str) or value not in options:
            raise UsageError(f"{name} must be one of {', '.join(options)}, got {_short(value)}")
        return value
    return check


def _text(value, name):
    if not isinstance(value, str) or not value.strip() or not value.isprintable():
        raise UsageError(f"{name} must be a non-empty line of text, got {_short(value)}")
    return value


def _numbers(n, minimum=None, maximum=None, nonzero=False):
    """A list of ``n`` finite numbers (each within the range); ``nonzero``: not all zero."""
    def check(value, name):
        if not isinstance(value, list) or len(value) != n:
            raise UsageError(f"{name} must be a list of {n} numbers, got {_short(value)}")
        out = [check_number(v, f"{name}: element {i}", minimum=minimum, maximum=maximum)
               for i, v in enumerate(value)]
        if nonzero and math.hypot(*out) < 1e-9:
            raise UsageError(f"{name} must be a direction (not all zero), got {_short(value)}")
        return out
    return check


def _names(value, name):
    if not isinstance(value, list) or not value or not all(isinstance(v, str) and v for v in value):
        raise UsageError(f"{name} must be a non-empty list of preset names, got {_short(value)}")
    return value


def _table(value, name):
    if not isinstance(value, dict):
        raise UsageError(f"{name} must be a table, got {_short(value)}")
    return value


_DIR = _numbers(3, -1e6, 1e6, nonzero=True)
# key -> (check, description); the defaults live in render_configs/realy.toml.
SCHEMA: dict[str, tuple] = {
    "name": (_text, "preset name"),
    "image.width": (_number(MIN_IMAGE_SIDE, MAX_IMAGE_SIDE, integer=True), "image width in pixels"),
    "image.height": (_number(MIN_IMAGE_SIDE, MAX_IMAGE_SIDE, integer=True), "image height in pixels"),
    "camera.fx": (_number(0, min_open=True), "focal length in pixels, x"),
    "camera.fy": (_number(0, min_open=True), "focal length in pixels, y: equal to fx"),
    "camera.cx": (_number(), "principal point x, OpenCV: pixel centres on integers"),
    "camera.cy": (_number(), "principal point y"),
    "camera.fill": (_number(0.01, 1), "fraction of the image the mesh spans in the frontal view"),
    "camera.forward": (_DIR, "frontal viewing direction, mesh frame"),
    "camera.up": (_DIR, "image-up direction, mesh frame"),
    "views.random": (_number(0, 64, integer=True), "random views besides the frontal one"),
    "views.min_angle_deg": (_number(0, 90), "smallest angle of a random view from frontal"),
    "views.max_angle_deg": (_number(0, 90, min_open=True), "largest angle of a random view from frontal"),
    "views.max_roll_deg": (_number(0, 90), "largest roll about the viewing axis"),
    "lights.presets": (_names, "light presets the views draw from"),
    "lights.power_jitter": (_number(0, 1, max_open=True), "relative random change of each light's power"),
    "lights.direction_jitter_deg": (_number(0, 90), "random change of each light's direction"),
    "light_presets": (_table, "named light set-ups"),
    "cycles.samples": (_number(1, MAX_SAMPLES, integer=True), "maximum samples per pixel"),
    "cycles.adaptive_sampling": (_bool, "stop sampling converged pixels"),
    "cycles.adaptive_threshold": (_number(0, 1), "noise threshold of adaptive sampling"),
    "cycles.adaptive_min_samples": (_number(0, 4096, integer=True), "samples before adaptive sampling may stop"),
    "cycles.denoise": (_bool, "denoise with OpenImageDenoise"),
    "cycles.denoise_quality": (_choice("HIGH", "BALANCED", "FAST"),
                               "OpenImageDenoise quality, Blender >= 4.1"),
    "cycles.denoise_prefilter": (_choice("NONE", "FAST", "ACCURATE"), "denoising of the albedo/normal guide passes"),
    "cycles.denoise_passes": (_choice("RGB", "RGB_ALBEDO", "RGB_ALBEDO_NORMAL"), "guide passes given to the denoiser"),
    "cycles.without_denoiser.samples": (_number(1, MAX_SAMPLES, integer=True),
                                        "samples per pixel when denoising is asked for but this Blender has no "
                                        "OpenImageDenoise"),
    "cycles.without_denoiser.adaptive_sampling": (_bool, "adaptive sampling in that case"),
    "cycles.without_denoiser.adaptive_threshold": (_number(0, 1), "adaptive threshold in that case"),
    "cycles.max_bounces": (_number(0, MAX_BOUNCES, integer=True), "light path: total bounces"),
    "cycles.diffuse_bounces": (_number(0, MAX_BOUNCES, integer=True), "light path: diffuse bounces"),
    "cycles.glossy_bounces": (_number(0, MAX_BOUNCES, integer=True), "light path: glossy bounces"),
    "cycles.transmission_bounces": (_number(0, MAX_BOUNCES, integer=True), "light path: transmission bounces"),
    "cycles.transparent_max_bounces": (_number(0, MAX_BOUNCES, integer=True), "light path: transparent bounces"),
    "cycles.caustics": (_bool, "reflective and refractive caustics"),
    "cycles.threads": (_number(0, 1024, integer=True), "render threads, 0: all cores"),
    "cycles.persistent_data": (_bool, "keep the scene (BVH, textures) between the views"),
    "cycles.tile_size": (_number(8, 8192, integer=True), "render tile size in pixels"),
    "cycles.seed": (_number(0, MAX_SEED, integer=True), "Cycles noise seed"),
    "material.roughness": (_number(0, 1), "skin roughness"),
    "material.skin_color": (_numbers(3, 0, 1), "colour of untextured meshes, linear RGB"),
    "output.crop_size": (_zero_or(MIN_IMAGE_SIDE, MAX_IMAGE_SIDE), "side of the cropped set in pixels, 0: none"),
    "output.crop_margin": (_number(0, 1, max_open=True), "margin around the foreground in the crop"),
    "output.mm_per_unit": (_number(0, min_open=True), "millimetres per mesh unit, stated in the outputs"),
}
#: Keys renamed since: old name -> new name (files written before are still read).
RENAMED_KEYS = {"output.mesh_unit_mm": "output.mm_per_unit"}
_LIGHT_KEYS = {"type": (_choice("AREA", "POINT", "SUN"), "light type"),
               "azimuth_deg": (_number(-360, 360), "azimuth to the camera's right"),
               "elevation_deg": (_number(-360, 360), "elevation"),
               "distance": (_number(0, 1000, min_open=True), "distance in camera distances"),
               "size": (_number(0, 100), "size in camera distances"),
               "energy": (_number(0, 1e6), "power / distance^2, or a SUN's strength")}


def _fail(problem: str, where) -> UsageError:
    return UsageError(problem, where)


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


def _read(path: Path, seen: tuple = ()) -> tuple[dict, dict[str, str], tuple[Path, ...]]:
    """(data, origin of each dotted key, files read) of a TOML file and the files it extends."""
    check_input_file(path, "render config", usage=True)  # a folder, a FIFO, missing: said, never opened
    try:
        text = path.read_bytes().decode("utf-8-sig")  # a BOM (Windows editors) is not part of the TOML
    except UnicodeDecodeError as exc:
        raise _fail(f"render config is not UTF-8 text (byte {exc.start})", path) from None
    except OSError as exc:
        raise _fail(f"render config cannot be read ({exc.strerror or exc})", path) from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise _fail(f"render config is not valid TOML ({exc})", path) from None
    label = str(path)
    parent = data.pop("extends", None)
    origin = {k: label for k in _flatten(data)}
    if parent is None:
        return data, origin, (path,)
    if not isinstance(parent, str) or not parent.strip():
        raise _fail(f"key 'extends' must be the path of another render config, got {parent!r}", path)
    base_path = Path(os.path.normpath(path.parent / parent))
    if os.path.realpath(base_path) in seen or os.path.realpath(base_path) == os.path.realpath(path):
        raise _fail(f"key 'extends' loops back to {base_path.name}", path)
    base, base_origin, files = _read(base_path, seen + (os.path.realpath(path),))
    return _merge(base, data), {**base_origin, **origin}, files + (path,)


def resolve(name_or_path: str | Path) -> Path:
    """A preset name (``realy``, ``preview``) or a path to a TOML file."""
    text = os.fspath(name_or_path)
    if not isinstance(text, str) or not text.strip():
        raise UsageError(f"--config must be a preset name or a TOML file, got {text!r}")
    p = Path(text)
    is_name = p.suffix != ".toml" and "/" not in text and os.sep not in text and text not in (".", "..")
    if is_name and (CONFIG_DIR / f"{text}.toml").is_file():
        return CONFIG_DIR / f"{text}.toml"
    if not is_name or os.path.lexists(p):
        return p
    known = ", ".join(sorted(x.stem for x in CONFIG_DIR.glob("*.toml")))
    raise UsageError(f"unknown render preset {text!r} (known: {known}; or give the path of a .toml file)",
                     CONFIG_DIR)


def parse_override(text: str):
    """``key=value`` with the value in TOML syntax (``cycles.samples=16``, ``camera.up=[0,1,0]``);
    a value that is not TOML is taken as a string (``cycles.denoise_quality=FAST``)."""
    if not isinstance(text, str):
        raise UsageError(f"override {text!r} is not key=value", "--set")
    key, sep, value = text.partition("=")
    key = key.strip()
    parts = key.split(".")
    if not sep or not key or not all(p.strip() and p == p.strip() for p in parts):
        raise UsageError(f"override {text!r} is not key=value with a dotted key (e.g. cycles.samples=16)", "--set")
    if not text.isprintable():
        raise UsageError(f"override {text!r} has an unprintable character", "--set")
    try:
        val = tomllib.loads(f"v = {value.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        val = value.strip()  # a bare string
    return key, val


def _nest(key: str, value) -> dict:
    *parents, leaf = key.split(".")
    node: dict = {leaf: value}
    for p in reversed(parents):
        node = {p: node}
    return node


def load_config(name_or_path: str | Path = "realy", overrides: list[str] | tuple = ()) -> RenderConfig:
    """The checked configuration as a nested dict (``cfg["cycles"]["samples"]``)."""
    if isinstance(overrides, str):  # one override given as a string, not a list of them
        overrides = [overrides]
    path = resolve(name_or_path)
    data, origin, files = _read(path)
    for text in overrides:
        key, val = parse_override(text)
        data = _merge(data, _nest(key, val))
        label = f"--set {text if len(text) <= 80 else text[:75] + ' ...'}"
        for k in _flatten(_nest(key, val)):
            origin[k] = label
    for old_key, new_key in RENAMED_KEYS.items():
        *parents, leaf = old_key.split(".")
        node = data
        for p in parents:
            node = node.get(p) if isinstance(node, dict) else None
        if isinstance(node, dict) and leaf in node:
            node[new_key.split(".")[-1]] = node.pop(leaf)  # only user files still use the old name
            origin[new_key] = origin.pop(old_key, str(path))
    flat = _flatten(data)
    for key, value in flat.items():
        where = origin.get(key, str(path))
        if key not in SCHEMA and any(k.startswith(key + ".") for k in SCHEMA):
            raise _fail(f"key {key!r} must be a table (of {_some(k for k in SCHEMA if k.startswith(key + '.'))}), "
                        f"got {_short(value)}", where)
        parent = next((k for k in SCHEMA if key.startswith(k + ".") and k != "light_presets"), None)
        if parent is not None:
            raise _fail(f"key {parent!r} ({SCHEMA[parent][1]}) must be a value, not a table", where)
        if key not in SCHEMA:
            near = difflib.get_close_matches(key, SCHEMA, n=1, cutoff=0.75)
            hint = f" (did you mean {near[0]!r}?)" if near else ""
            raise _fail(f"unknown key {key!r}{hint}", where)
        check, desc = SCHEMA[key]
        try:
            checked = check(value, f"key {key!r} ({desc})")
        except UsageError as exc:
            raise _fail(exc.problem, where) from None
        *parents, leaf = key.split(".")
        node = data
        for p in parents:
            node = node[p]
        node[leaf] = checked
    missing = [k for k in SCHEMA if k not in flat]
    if missing:
        hint = "" if len(files) > 1 else f'; start the file with extends = "{CONFIG_DIR / "realy.toml"}" to get them'
        raise _fail(f"missing keys: {_some(missing)}{hint}", str(path))
    views = data["views"]
    if views["min_angle_deg"] > views["max_angle_deg"]:
        raise _fail(f"key 'views.min_angle_deg' ({views['min_angle_deg']:g}) is above 'views.max_angle_deg' "
                    f"({views['max_angle_deg']:g})", _where(origin, path, "views.min_angle_deg", "views.max_angle_deg"))
    _check_lights(data, origin, path)
    cfg = RenderConfig(data)
    cfg["source"] = str(path)
    cfg.origin, cfg.files = origin, files
    return cfg


def _some(keys, n: int = 4) -> str:
    keys = list(keys)
    return ", ".join(keys[:n]) + (f" and {len(keys) - n} more" if len(keys) > n else "")


def _where(origin: dict, path, *keys: str) -> str:
    labels = [origin[k] for k in keys if k in origin]
    return next((lab for lab in labels if lab.startswith("--set")), labels[0] if labels else str(path))


def _check_lights(data: dict, origin: dict, path: Path) -> None:
    presets = data["light_presets"]
    where = _where(origin, path, "light_presets")
    if not presets:
        raise _fail("key 'light_presets' is empty: at least one light set-up is needed", where)
    for name in data["lights"]["presets"]:
        if name not in presets:
            raise _fail(f"key 'lights.presets' names an unknown preset {name!r} (known: {sorted(presets)})",
                        _where(origin, path, "lights.presets", "light_presets"))
    for name, preset in presets.items():
        key = f"light_presets.{name}"
        if not isinstance(preset, dict) or set(preset) != {"lights"}:
            raise _fail(f"key {key!r} must be a table with one key, 'lights' (a list of lights)", where)
        lights = preset["lights"]
        if not isinstance(lights, list) or not lights:
            raise _fail(f"key '{key}.lights' must be a non-empty list of lights", where)
        for i, light in enumerate(lights):
            at = f"{key}.lights[{i}]"
            if not isinstance(light, dict) or set(light) != set(_LIGHT_KEYS):
                raise _fail(f"key {at!r} must be a table with exactly the keys {sorted(_LIGHT_KEYS)}", where)
            for k, (check, desc) in _LIGHT_KEYS.items():
                try:
                    light[k] = check(light[k], f"key '{at}.{k}' ({desc})")
                except UsageError as exc:
                    raise _fail(exc.problem, where) from None


def check_camera(cfg: dict) -> None:
    """The camera checks that need the image size: square pixels, a focal length Blender can
    hold, the principal point inside the image, ``forward`` and ``up`` not parallel. Called
    before a REALY render (the preview scene renders through cameras of its own and skips it)."""
    cam, img = cfg["camera"], cfg["image"]
    where = cfg.where if isinstance(cfg, RenderConfig) else (lambda *k: cfg.get("source"))
    W, H = img["width"], img["height"]
    if not math.isclose(cam["fx"], cam["fy"], rel_tol=1e-9):
        raise UsageError(f"key 'camera.fy' ({cam['fy']:g}) must equal 'camera.fx' ({cam['fx']:g}): a Blender camera "
                         "has square pixels", where("camera.fy", "camera.fx"))
    if cam["fx"] * SENSOR_WIDTH_MM / W < MIN_LENS_MM:
        raise UsageError(f"key 'camera.fx' ({cam['fx']:g}) is below {W / SENSOR_WIDTH_MM:g} px, the widest view a "
                         f"Blender camera takes at a width of {W} px", where("camera.fx", "image.width"))
    for key, size in (("cx", W), ("cy", H)):
        if not -0.5 <= cam[key] <= size - 0.5:
            raise UsageError(f"key 'camera.{key}' ({cam[key]:g}) is outside the image (-0.5 .. {size - 0.5:g} for "
                             f"{'width' if key == 'cx' else 'height'} {size})",
                             where(f"camera.{key}", f"image.{'width' if key == 'cx' else 'height'}"))
    fwd, up = cam["forward"], cam["up"]
    nf, nu = math.hypot(*fwd), math.hypot(*up)
    cos = abs(sum(a * b for a, b in zip(fwd, up))) / (nf * nu)
    if cos > 0.99:
        raise UsageError("keys 'camera.forward' and 'camera.up' are (nearly) parallel",
                         where("camera.up", "camera.forward"))
