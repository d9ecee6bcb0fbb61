"""Seconds per REALY view with Cycles on the CPU: the fastest settings that keep 40 dB, vs Blender's defaults.

What it measures, in one run (``realy_build.render.render_subject``, the ``realy`` preset: 1024 x 1024,
fx = fy = 2500, the frontal view + 4 random views of seed 0, black background):

1. The scene: menpo3d's textured head scan ``james`` (12,228 triangles, millimetres, image-up -y)
   subdivided twice at the edge midpoints (each triangle into 4, UVs split the same way): 195,648
   triangles, the same surface and texture. ``--mesh`` renders another scan instead (as it is).
2. A reference: 1024 samples per pixel, adaptive sampling off, no denoising, the light paths of
   ``realy.toml``, Cycles seed 1 (independent of the seed-0 noise of the candidates). It takes
   15-20 minutes per 1024 x 1024 view on 2 cores, so it is cached in the work folder under a hash of
   the settings, the mesh files and the Blender version, and reused by later runs (every run checks
   its cameras and lights against the cached reference's; ``--fresh-reference`` renders it again).
   ``--reference-views K`` renders only the first K views (PSNR is then over those).
3. A greedy coordinate search from the preset over the Cycles settings: samples {4, 8, ..., 128}
   (from the current count down while 40 dB holds, up while it does not), denoising
   (OpenImageDenoise) toggled with its own samples sweep, the adaptive-sampling threshold {0.01,
   0.02, 0.05, off}, light paths (max, diffuse, glossy bounces) {(12,4,4), (4,2,1), (2,1,1)} --
   samples, adaptive and light paths twice if the first pass changed anything -- then persistent
   data on/off (the BVH and texture kept across the views), tile size {256, 2048}, threads {1, 2}.
   The chosen configuration is the fastest of all those tried that keeps 40 dB. Every
   configuration renders all views in a fresh process (after an untimed warm-up render that loads
   Cycles' kernels and OpenImageDenoise) and is scored by the PSNR of its 8-bit RGB against the
   reference, per view, over the whole image and over the foreground (``view_NN_mask.png``). The
   black background inflates the whole-image PSNR, so the criterion is the stricter foreground PSNR:
   its minimum over the views must be >= 40 dB. Seconds per view are render_subject's
   ``views[i]["seconds"]`` (RGB render + 1-sample depth render + writing the files; the crop set is
   off, ``output.crop_size=0``, so its extra depth render per view is not counted); Cycles' own render
   jobs are timed as well (render_init -> render_complete handlers, wall and CPU seconds) to split
   them up. ``--no-search`` times only the preset and the defaults.
4. Blender's factory Cycles settings (read from bpy itself: ``CyclesRenderSettings`` property
   defaults, printed), timed on the same scene and views, then the chosen settings once more; the
   chosen seconds per view are the mean of its two runs, and the ratio is defaults / chosen.
5. Optionally (``--noise-check``) the reference's own noise: view 0 rendered again at the
   reference settings with another seed; a noise-free image would score about 3 dB above the PSNR
   between the two references.

6. ``--without-denoiser`` (with ``--blender /usr/bin/blender``, Debian's 3.4 built without
   OpenImageDenoise): instead of the search, the fewest samples without denoising that keep the
   40 dB, for ``[cycles.without_denoiser]`` in realy.toml -- samples 16, 24, 32, 48, ... upwards with
   the preset's adaptive sampling until the criterion holds, then the adaptive threshold (0.005,
   0.02, off) at that count and the one below it; the fastest that keeps 40 dB is the choice. Last
   row: the preset itself as that Blender renders it with the choice (its fallback), scored the same.
   ``--blender BINARY`` runs every render (and the reference: shading differs between Blender
   versions) with that binary (``BINARY -b -P benchmarks/render_speed.py -- --worker SPEC``).

Everything other than the Cycles settings (camera, lights, colour management "Standard", black
world) is the preset's in every configuration. Timings are wall-clock on a shared machine: other work
running at the same time slows them down (the load average is recorded before and after every
configuration, and "util" = CPU seconds / (wall seconds x threads) of the renders, ~0.98 when the
cores are free).

Usage::

    .venv/bin/python benchmarks/render_speed.py [--quick] [--out results.json]
        [--reference-views K] [--no-search] [--noise-check] [--repeat N] [--work DIR]
        [--data MENPO3D_DATA] [--mesh SCAN.obj] [--set KEY=VALUE] [--keep-renders] [--fresh-reference]
        [--blender BINARY] [--without-denoiser]

``--quick``: 2 views at 512 x 512 (fx = 1250), a 256-sample reference and a smaller search; a smoke
test of ~5-10 minutes. The full run on an idle 2-core machine: the reference once (~15-20 min per view,
then cached), the search ~30-40 min, Blender's defaults ~10-20 min.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks._machine import machine_info, write_results  # noqa: E402
from realy_build.core.obj import read_obj, write_obj  # noqa: E402
from realy_build.render_config import load_config, parse_override  # noqa: E402

PSNR_MIN_DB = 40.0
TARGET_S_PER_VIEW = 10.0
DEFAULT_DATA = ROOT.parent / "shared" / "anchors" / "menpo3d_data"
QUICK_OVERRIDES = ["image.width=512", "image.height=512", "camera.fx=1250.0", "camera.fy=1250.0",
                   "camera.cx=256.0", "camera.cy=256.0"]
# Cycles keys of the searched configurations, in the order of the table.
KEYS = ("samples", "adaptive_sampling", "adaptive_threshold", "denoise", "denoise_quality", "denoise_prefilter",
        "denoise_passes", "max_bounces", "diffuse_bounces",
        "glossy_bounces", "persistent_data", "tile_size", "threads")
LIGHT_PATHS = ((12, 4, 4), (4, 2, 1), (2, 1, 1))
WITHOUT_DENOISER_GRID = (16, 24, 32, 48, 64, 96, 128, 192, 256)
REF_SEED = 1  # Cycles seed of the reference: its noise is independent of the candidates' (seed 0)


# ----------------------------------------------------------------------------------------- scene

def midpoint_subdivide(values: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each triangle into 4 at its edge midpoints; ``values`` are per-index (xyz or uv).

    Applied with the same face order to (vertices, faces) and (uv, face_uv), the UVs are split
    exactly like the geometry (seams stay seams: UV edges are their own indices).
    """
    f = np.asarray(faces, dtype=np.int64)
    edges = np.sort(np.stack([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=2).reshape(-1, 2)
    uniq, inv = np.unique(edges, axis=0, return_inverse=True)
    inv = inv.reshape(3, len(f)) + len(values)
    mids = (values[uniq[:, 0]] + values[uniq[:, 1]]) / 2
    m01, m12, m20 = inv
    v0, v1, v2 = f.T
    out = np.concatenate([np.stack(t, axis=1) for t in
                          ((v0, m01, m20), (m01, v1, m12), (m20, m12, v2), (m01, m12, m20))])
    return np.vstack([values, mids]), out


def prepare_mesh(src: Path, work: Path, levels: int) -> Path:
    """The scan subdivided ``levels`` times, written into ``work/mesh`` beside its MTL and texture."""
    if levels == 0:
        return src
    dest = work / "mesh"
    out = dest / f"{src.stem}_sub{levels}.obj"
    stamp = dest / f"{out.name}.source"
    ident = f"{src.resolve()} {src.stat().st_size} {src.stat().st_mtime_ns} {levels}"
    if out.is_file() and stamp.is_file() and stamp.read_text() == ident:
        return out
    mesh = read_obj(src)
    if mesh.uv is None or mesh.face_uv is None:
        raise SystemExit(f"render_speed: {src} has no UV coordinates (a textured scan is needed)")
    v, f, uv, fuv = mesh.vertices, mesh.faces, mesh.uv, mesh.face_uv
    for _ in range(levels):
        v, f_new = midpoint_subdivide(v, f)
        uv, fuv = midpoint_subdivide(uv, fuv)
        f = f_new
    sub = mesh.copy(v)
    sub.faces, sub.uv, sub.face_uv = f, uv, fuv
    dest.mkdir(parents=True, exist_ok=True)
    if mesh.mtllib:
        mtl = src.parent / mesh.mtllib
        shutil.copyfile(mtl, dest / mesh.mtllib)
        for line in mtl.read_text(errors="replace").splitlines():
            toks = line.split(None, 1)
            if len(toks) == 2 and toks[0].startswith("map_"):
                name = toks[1].split()[-1]
                shutil.copyfile(src.parent / name, dest / name)
    write_obj(out, sub)
    stamp.write_text(ident)
    return out


def mesh_identity(mesh_path: Path) -> str:
    """Hash of the mesh file and the files it names (MTL, textures): part of the reference's key."""
    h = hashlib.sha256(mesh_path.read_bytes())
    folder = mesh_path.parent
    for line in mesh_path.read_text(errors="replace").splitlines()[:50]:
        if line.startswith("mtllib "):
            mtl = folder / line.split(None, 1)[1].strip()
            if mtl.is_file():
                h.update(mtl.read_bytes())
                for ml in mtl.read_text(errors="replace").splitlines():
                    toks = ml.split(None, 1)
                    if len(toks) == 2 and toks[0].startswith("map_") and (folder / toks[1].split()[-1]).is_file():
                        h.update(hashlib.sha256((folder / toks[1].split()[-1]).read_bytes()).digest())
    return h.hexdigest()


# ---------------------------------------------------------------------------------------- worker

def _worker(spec_path: str) -> int:
    """Render one configuration in this (fresh) process: warm-up, then render_subject, timed."""
    spec = json.loads(Path(spec_path).read_text())
    import bpy

    from realy_build.rendering.views import render_subject

    if spec.get("query_defaults"):
        Path(spec["result"]).write_text(json.dumps(_blender_defaults(bpy)))
        return 0
    events: list[tuple[str, float]] = []

    def stamp(name):
        @bpy.app.handlers.persistent
        def handler(*_):
            events.append((name, time.perf_counter(), time.process_time()))
        return handler

    for name in ("render_init", "render_complete", "render_cancel"):
        getattr(bpy.app.handlers, name).append(stamp(name))
    mesh = Path(spec["mesh"])
    if spec.get("warmup", True):  # kernels, OpenImageDenoise, texture file in the OS cache: not timed
        warm = load_config("realy", spec["base_overrides"] + [
            "views.random=0", "image.width=64", "image.height=64", "camera.fx=156.25", "camera.fy=156.25",
            "camera.cx=32.0", "camera.cy=32.0", "cycles.samples=2", "cycles.denoise=true", "output.crop_size=0"])
        render_subject(mesh, Path(spec["out"]).with_name(Path(spec["out"]).name + ".warmup"), warm, spec["seed"],
                       quiet=True)
        shutil.rmtree(Path(spec["out"]).with_name(Path(spec["out"]).name + ".warmup"), ignore_errors=True)
    events.clear()
    cfg = load_config("realy", spec["base_overrides"] + spec["overrides"])
    t0 = time.perf_counter()
    manifest = render_subject(mesh, Path(spec["out"]), cfg, spec["seed"], quiet=True)
    wall = time.perf_counter() - t0
    jobs, cpu, start = [], [], None  # Cycles' render jobs: wall and CPU seconds (all threads) each
    for name, t, c in events:
        if name == "render_init":
            start = (t, c)
        elif start is not None:
            jobs.append(round(t - start[0], 3))
            cpu.append(round(c - start[1], 3))
            start = None
    Path(spec["result"]).write_text(json.dumps({"manifest": manifest, "render_jobs_s": jobs, "render_jobs_cpu_s": cpu,
                                                "wall_s": wall, "cycles": cfg["cycles"]}))
    return 0


def _handler_only_worker(spec: dict) -> int:
    """The baseline of ``--signal-latency``: render_subject behind ``run_command`` (SIGTERM raises
    in the main thread when Python next runs, staging removed on the way out) without the command
    line's watcher thread."""
    from realy_build.core.console import run_command
    from realy_build.rendering.views import render_subject

    cfg = load_config("realy", spec["overrides"])
    return run_command("render_speed", lambda: render_subject(spec["mesh"], spec["out"], cfg, 0, quiet=True) and 0)


LATENCY_OVERRIDES = ["image.width=512", "image.height=512", "camera.fx=1250.0", "camera.fy=1250.0", "camera.cx=256.0",
                     "camera.cy=256.0", "cycles.samples=256", "cycles.adaptive_sampling=false", "cycles.denoise=false",
                     "views.random=0", "output.crop_size=0"]


def signal_latency(args) -> int:
    """SIGTERM 2 s into one Cycles render of james (512 x 512, 256 samples: ~20-30 s on 2 cores):
    seconds to the exit of ``realy-render`` (its watcher thread ends the process during the render)
    and of the baseline (Python's handler alone: it runs when the render returns, inside Cycles'
    Python render callback, where Blender swallows the exception; ``cycles_render`` raises it again
    after the render), the exit code, and whether each left its staging folder or wrote its output.
    Both in this run, one after the other."""
    mesh = (args.mesh or find_data(args.data) / "james.obj").resolve()
    rows = []
    for mode in ("realy-render", "python handler only"):
        out = args.work / "latency" / mode.replace(" ", "-") / "james"
        shutil.rmtree(out.parent, ignore_errors=True)
        out.parent.mkdir(parents=True)
        if mode == "realy-render":
            cmd = [sys.executable, "-m", "realy_build.render", "--mesh", str(mesh), "--out", str(out), "--quiet",
                   *sum((["--set", o] for o in LATENCY_OVERRIDES), [])]
        else:
            cmd = [sys.executable, str(Path(__file__).resolve()), "--handler-only-worker",
                   json.dumps({"mesh": str(mesh), "out": str(out), "overrides": LATENCY_OVERRIDES})]
        proc = subprocess.Popen(cmd, cwd=str(ROOT), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                                env={**os.environ, "PYTHONPATH": str(ROOT)})
        t0 = time.monotonic()
        while not list(out.parent.glob(".james.partial-*")) and proc.poll() is None and time.monotonic() - t0 < 120:
            time.sleep(0.02)
        time.sleep(2.0)
        t_sig = time.monotonic()
        proc.send_signal(15)
        err = proc.communicate(timeout=900)[1]
        seconds = time.monotonic() - t_sig
        left = [p.name for p in out.parent.glob(".james.*")]
        rows.append({"mode": mode, "exit_code": proc.returncode, "seconds_to_exit": round(seconds, 3),
                     "staging_left": left, "output_written": out.exists(),
                     "last_line": (err.strip().splitlines() or [""])[-1]})
        print(f"{mode:<20} exit {proc.returncode} {seconds:7.2f} s after SIGTERM, staging left {left}, output "
              f"{'written' if out.exists() else 'not written'}: {rows[-1]['last_line']}", flush=True)
    write_results(args.out, {"benchmark": "render_speed --signal-latency", "machine": machine_info(),
                             "overrides": LATENCY_OVERRIDES, "mesh": str(mesh), "runs": rows})
    return 0


def _blender_defaults(bpy) -> dict:
    """Blender's factory Cycles settings: the RNA defaults of CyclesRenderSettings / RenderSettings."""
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    cyc_props = type(scene.cycles).bl_rna.properties
    ren_props = type(scene.render).bl_rna.properties
    names = ("samples", "use_adaptive_sampling", "adaptive_threshold", "adaptive_min_samples", "use_denoising",
             "max_bounces", "diffuse_bounces", "glossy_bounces", "transmission_bounces", "volume_bounces",
             "transparent_max_bounces", "caustics_reflective", "caustics_refractive", "tile_size", "use_auto_tile",
             "use_light_tree", "sample_clamp_direct", "sample_clamp_indirect", "filter_width", "seed")
    out = {n: cyc_props[n].default for n in names if n in cyc_props.keys()}  # (no light tree before 3.5)
    out["adaptive_threshold"] = float(f"{out['adaptive_threshold']:.6g}")  # float32 0.0099999998 -> 0.01
    out["denoiser"] = scene.cycles.denoiser  # the enum's RNA default is a bit flag; the scene's value is clean
    for n in ("denoising_quality", "denoising_prefilter", "denoising_input_passes"):
        if hasattr(scene.cycles, n):  # (quality: Blender 4.1+)
            out[n] = getattr(scene.cycles, n)
    out["use_persistent_data"] = ren_props["use_persistent_data"].default
    out["threads_mode"] = ren_props["threads_mode"].default
    out["blender"] = bpy.app.version_string
    return out


def defaults_as_cycles(d: dict) -> dict:
    """The factory defaults in the config's ``cycles`` keys."""
    if d["caustics_reflective"] != d["caustics_refractive"]:
        print("render_speed: note: Blender's default reflective and refractive caustics differ; the config has one "
              "switch, using the reflective one", file=sys.stderr)
    return {"samples": d["samples"], "adaptive_sampling": d["use_adaptive_sampling"],
            "adaptive_threshold": d["adaptive_threshold"], "adaptive_min_samples": d["adaptive_min_samples"],
            "denoise": d["use_denoising"], "denoise_quality": d.get("denoising_quality", "HIGH"),
            "denoise_prefilter": d["denoising_prefilter"], "denoise_passes": d["denoising_input_passes"],
            "max_bounces": d["max_bounces"], "diffuse_bounces": d["diffuse_bounces"],
            "glossy_bounces": d["glossy_bounces"], "transmission_bounces": d["transmission_bounces"],
            "transparent_max_bounces": d["transparent_max_bounces"], "caustics": d["caustics_reflective"],
            "persistent_data": d["use_persistent_data"], "tile_size": d["tile_size"],
            "threads": 0 if d["threads_mode"] == "AUTO" else os.cpu_count()}


# ---------------------------------------------------------------------------------------- runner

def _toml(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    return str(v)


def cycles_overrides(c: dict, prefix: str = "cycles") -> list[str]:
    out = []
    for k, v in c.items():
        out += cycles_overrides(v, f"{prefix}.{k}") if isinstance(v, dict) else [f"{prefix}.{k}={_toml(v)}"]
    return out


def config_id(c: dict) -> str:
    return hashlib.sha1(json.dumps(c, sort_keys=True).encode()).hexdigest()[:10]


class Runner:
    def __init__(self, args, mesh: Path, base_overrides: list[str], n_views: int):
        self.args, self.mesh, self.base, self.n_views = args, mesh, base_overrides, n_views
        self.work = args.work
        self.logs = self.work / "logs"
        self.logs.mkdir(parents=True, exist_ok=True)

    def run(self, overrides: list[str], out: Path, label: str, warmup: bool = True) -> dict:
        """Render the views with ``overrides`` in a fresh process; the worker's result."""
        spec = {"mesh": str(self.mesh), "out": str(out), "seed": 0, "warmup": warmup,
                "base_overrides": self.base + [f"views.random={self.n_views - 1}", "output.crop_size=0"],
                "overrides": overrides, "result": str(out.with_name(out.name + ".result.json"))}
        return self._call(spec, label)

    def _call(self, spec: dict, label: str) -> dict:
        spec_path = self.logs / f"{label}.spec.json"
        spec_path.write_text(json.dumps(spec, indent=1))
        log = self.logs / f"{label}.log"
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        script = str(Path(__file__).resolve())
        if self.args.blender:  # a Blender binary runs this script as the worker (its own Python and bpy)
            cmd = [str(self.args.blender), "-b", "--factory-startup", "--python-exit-code", "1", "-P", script, "--",
                   "--worker", str(spec_path)]
        else:
            cmd = [sys.executable, script, "--worker", str(spec_path)]
        with open(log, "w") as fh:
            proc = subprocess.run(cmd, stdout=fh, stderr=subprocess.STDOUT, env=env, cwd=str(ROOT))
        if proc.returncode:
            tail = "\n".join(log.read_text(errors="replace").splitlines()[-15:])
            raise SystemExit(f"render_speed: the render of {label} failed ({proc.returncode}); log {log}:\n{tail}")
        result = json.loads(Path(spec["result"]).read_text())
        Path(spec["result"]).unlink()
        return result


def psnr(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None) -> float:
    d = a.astype(np.float64) - b.astype(np.float64)
    if mask is not None:
        d = d[mask]
    mse = float(np.mean(d * d)) if d.size else 0.0
    return math.inf if mse == 0 else 10 * math.log10(255.0 ** 2 / mse)


def same(a, b, rtol: float = 1e-5) -> bool:
    """JSON values equal, numbers up to ``rtol`` (float32 snapping moves a light by ~1e-5 mm)."""
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(same(a[k], b[k], rtol) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(same(x, y, rtol) for x, y in zip(a, b))
    if isinstance(a, (int, float)) and isinstance(b, (int, float)) and not isinstance(a, bool):
        return math.isclose(a, b, rel_tol=rtol, abs_tol=1e-6)
    return a == b


def score(out: Path, ref_dir: Path, n: int) -> list[dict]:
    """PSNR of each of the first ``n`` views against the reference: whole image and foreground."""
    from realy_build.core.png import read_png

    res = []
    for i in range(n):
        name = f"view_{i:02d}"
        for kind, keys in (("camera", ("K", "R", "t", "width", "height")), ("light", ("lights",))):
            mine, theirs = (json.loads((d / f"{name}_{kind}.json").read_text()) for d in (out, ref_dir))
            if not all(same(mine.get(k), theirs.get(k)) for k in keys):
                raise SystemExit(f"render_speed: {name}_{kind}.json of {out} differs from the reference's ({ref_dir}): "
                                 "the reference is stale (render.py changed?); run again with --fresh-reference")
        a, b = read_png(out / f"{name}_rgb.png"), read_png(ref_dir / f"{name}_rgb.png")
        mask = read_png(ref_dir / f"{name}_mask.png") > 0
        if a.shape != b.shape or not np.array_equal(mask, read_png(out / f"{name}_mask.png") > 0):
            print(f"render_speed: note: {name}: the mask of {out.name} differs from the reference's", flush=True)
        res.append({"view": name, "psnr_db": round(psnr(a, b), 3), "psnr_fg_db": round(psnr(a, b, mask), 3),
                    "foreground_fraction": round(float(mask.mean()), 4)})
    return res


def summarise(result: dict) -> dict:
    views = result["manifest"]["views"]
    secs = [v["seconds"] for v in views]
    jobs, cpu = result["render_jobs_s"], result["render_jobs_cpu_s"]
    split = []
    for i, s in enumerate(secs):
        if len(jobs) >= 2 * len(secs):
            rgb, depth, c = jobs[2 * i], jobs[2 * i + 1], round(cpu[2 * i] + cpu[2 * i + 1], 3)
        else:
            rgb = depth = c = None
        split.append({"seconds": s, "rgb_render_s": rgb, "depth_render_s": depth,
                      "other_s": round(s - rgb - depth, 3) if rgb is not None else None, "render_cpu_s": c})
    cpus = [b["render_cpu_s"] for b in split if b["render_cpu_s"] is not None]
    threads = result["cycles"]["threads"] or os.cpu_count()
    render_wall = sum(b["rgb_render_s"] + b["depth_render_s"] for b in split if b["rgb_render_s"] is not None)
    util = round(sum(cpus) / render_wall / threads, 3) if cpus and render_wall else None
    return {"seconds_per_view": secs, "mean_s_per_view": round(float(np.mean(secs)), 3),
            # render_subject's time outside the views: reading the mesh, building the scene, moving the folder
            "setup_s": round(result["wall_s"] - result["manifest"]["seconds"], 2),
            "mean_render_cpu_s_per_view": round(float(np.mean(cpus)), 3) if cpus else None,
            "cpu_utilisation": util,
            "total_s": result["manifest"]["seconds"], "breakdown": split,
            "denoise_effective": result["manifest"]["cycles"]["denoise"], "blender": result["manifest"]["blender"],
            # what was rendered: a Blender without OpenImageDenoise renders cycles.without_denoiser instead
            "samples_effective": result["manifest"]["cycles"]["samples"],
            "denoiser_missing": bool(result["manifest"]["cycles"].get("denoiser_missing"))}


def code_hash() -> str:
    h = hashlib.sha256()
    for p in ("realy_build/render.py",
              *sorted(str(q.relative_to(ROOT)) for q in (ROOT / "realy_build/rendering").glob("*.py")),
              "realy_build/core/camera.py"):
        h.update((ROOT / p).read_bytes())
    return h.hexdigest()[:16]


def get_reference(runner: Runner, args, preset_cycles: dict, blender: str, mesh: Path, n_ref: int,
                  ref_samples: int, seed: int = REF_SEED, label: str = "reference") -> tuple[Path, dict]:
    """The reference renders of the first ``n_ref`` views, cached under a hash of what sets their pixels."""
    ref_cycles = {**preset_cycles, "samples": ref_samples, "adaptive_sampling": False, "denoise": False,
                  "seed": seed}
    cfg = load_config("realy", runner.base + cycles_overrides(ref_cycles))
    for k in ("source", "views"):
        cfg.pop(k, None)
    for k in ("denoise_quality", "denoise_prefilter", "denoise_passes", "without_denoiser"):  # no denoising in a
        cfg["cycles"].pop(k, None)                                                          # reference
    cfg.pop("output", None)
    # The key: everything in the config that sets the pixels, the mesh files, Blender. Not render.py's code
    # (edited often): its hash is stored and compared, and every scored run checks its cameras and lights
    # against the reference's (score()); --fresh-reference renders it again.
    key = hashlib.sha256(json.dumps({"cfg": cfg, "views": load_config("realy")["views"], "mesh": mesh_identity(mesh),
                                     "blender": blender}, sort_keys=True, default=str).encode()).hexdigest()[:16]
    code = code_hash()
    ref_dir = runner.work / "reference" / key
    info_path = ref_dir / "reference.json"
    if info_path.is_file() and not args.fresh_reference:
        info = json.loads(info_path.read_text())
        if info["n_views"] >= n_ref:
            if info.get("code") != code:
                print(f"{label}: note: the rendering code or core/camera.py changed since the cached reference "
                      f"was rendered ({info.get('rendered')}); reusing it (cameras and lights are checked per run; "
                      "--fresh-reference if the shading changed)", flush=True)
            print(f"{label}: cached, {info['n_views']} views at {ref_samples} samples ({ref_dir})", flush=True)
            return ref_dir, {**info, "cached": True}
    print(f"{label}: rendering {n_ref} view(s) at {ref_samples} samples (adaptive off, no denoising, "
          f"Cycles seed {seed}) -> {ref_dir}", flush=True)
    runner_ref = Runner(args, mesh, runner.base, n_ref)
    result = runner_ref.run(cycles_overrides(ref_cycles), ref_dir, label, warmup=False)
    s = summarise(result)
    info = {"n_views": n_ref, "cycles": result["cycles"], "key": key, "code": code,
            "seconds_per_view": s["seconds_per_view"],
            "mean_s_per_view": s["mean_s_per_view"], "blender": blender,
            "rendered": time.strftime("%Y-%m-%d %H:%M:%S")}
    info_path.write_text(json.dumps(info, indent=1))
    print(f"{label}: {s['mean_s_per_view']:.1f} s/view ({', '.join(f'{x:.0f}' for x in s['seconds_per_view'])})",
          flush=True)
    return ref_dir, {**info, "cached": False}


# ---------------------------------------------------------------------------------------- search

class Search:
    def __init__(self, runner: Runner, ref_dir: Path, n_ref: int, keep: bool, repeat: int = 1):
        self.runner, self.ref_dir, self.n_ref, self.keep, self.repeat = runner, ref_dir, n_ref, keep, max(1, repeat)
        self.tried: dict[str, dict] = {}
        self.order: list[str] = []
        self.count = 0

    def evaluate(self, c: dict, stage: str, extra: bool = False) -> dict:
        """Render and score configuration ``c`` (once; ``extra``: again, kept out of the search's list)."""
        cid = config_id(c)
        if cid in self.tried and not extra:
            return self.tried[cid]
        self.count += 1
        n = self.count
        out = self.runner.work / "runs" / f"{n:02d}-{cid}"
        shutil.rmtree(out, ignore_errors=True)
        load0 = os.getloadavg()[0]
        runs = []
        for k in range(self.repeat):  # each in a fresh process; the fastest counts (timing noise only slows down)
            o = out if k == 0 else out.with_name(f"{out.name}.r{k}")
            runs.append(summarise(self.runner.run(cycles_overrides(c), o,
                                                  f"run{n:02d}-{cid}" + (f".r{k}" if k else ""))))
            if k:
                shutil.rmtree(o, ignore_errors=True)
        best = min(runs, key=lambda r: r["mean_s_per_view"])
        rec = {"n": n, "id": cid, "stage": stage, "cycles": dict(c), **best,
               "load_avg_1min": [round(load0, 2), round(os.getloadavg()[0], 2)]}
        if self.repeat > 1:
            rec["mean_s_per_view_repeats"] = [r["mean_s_per_view"] for r in runs]
        rec["psnr"] = score(out, self.ref_dir, min(self.n_ref, len(rec["seconds_per_view"])))
        rec["min_psnr_fg_db"] = min(p["psnr_fg_db"] for p in rec["psnr"])
        rec["min_psnr_db"] = min(p["psnr_db"] for p in rec["psnr"])
        rec["ok"] = rec["min_psnr_fg_db"] >= PSNR_MIN_DB
        if not self.keep:
            shutil.rmtree(out, ignore_errors=True)
        if not extra:
            self.tried[cid] = rec
            self.order.append(cid)
        print(row(rec), flush=True)
        return rec

    def best_of(self, recs: list[dict], current: dict) -> dict:
        ok = [r for r in recs if r["ok"]]
        return min(ok, key=lambda r: r["mean_s_per_view"]) if ok else current

    def sweep_samples(self, cur: dict, values: list[int], stage: str) -> dict:
        """Quality rises with samples: go down from the current count while 40 dB holds, up while it does not."""
        r0 = self.evaluate(cur["cycles"], stage)
        s0 = cur["cycles"]["samples"]
        recs = [r0]
        if r0["ok"]:
            for s in sorted((v for v in values if v < s0), reverse=True):
                r = self.evaluate({**cur["cycles"], "samples": s}, stage)
                recs.append(r)
                if not r["ok"]:
                    break
        else:
            for s in sorted(v for v in values if v > s0):
                r = self.evaluate({**cur["cycles"], "samples": s}, stage)
                recs.append(r)
                if r["ok"]:
                    break
        return self.best_of(recs, r0)

    def choice(self, cur: dict, variants: list[dict], stage: str) -> dict:
        recs = [self.evaluate(cur["cycles"], stage)] + [self.evaluate({**cur["cycles"], **v}, stage) for v in variants]
        return self.best_of(recs, recs[0])


def without_denoiser_search(search: Search, preset: dict) -> dict:
    """The fewest samples (of :data:`WITHOUT_DENOISER_GRID`) that keep 40 dB without denoising,
    with the preset's adaptive sampling; then the adaptive threshold at that count (0.005, 0.02,
    off: is it the threshold or the count that limits?); then the preset itself with
    ``cycles.without_denoiser`` set to the fastest configuration found, which is what a Blender
    without OpenImageDenoise renders (with the bpy wheel, which has it, that row is the denoised
    preset). Returns the rows and the choice, for ``[cycles.without_denoiser]`` in realy.toml."""
    base = {**preset, "denoise": False}
    recs = []
    for samples in WITHOUT_DENOISER_GRID:
        recs.append(search.evaluate({**base, "samples": samples}, "no-denoiser"))
        if recs[-1]["ok"]:
            break
    found = recs[-1]["cycles"]["samples"] if recs[-1]["ok"] else None
    if found is not None:
        lower = [s for s in WITHOUT_DENOISER_GRID if s < found][-1:]
        for samples in [found, *lower]:
            for thr in (0.005, 0.02):
                recs.append(search.evaluate({**base, "samples": samples, "adaptive_sampling": True,
                                             "adaptive_threshold": thr}, "no-denoiser"))
            recs.append(search.evaluate({**base, "samples": samples, "adaptive_sampling": False}, "no-denoiser"))
    ok = [r for r in recs if r["ok"]]
    best = min(ok, key=lambda r: r["mean_s_per_view"]) if ok else None
    out = {"grid": list(WITHOUT_DENOISER_GRID), "rows": [r["id"] for r in recs], "chosen": None, "preset_check": None}
    if best is not None:
        c = best["cycles"]
        table = {k: c[k] for k in ("samples", "adaptive_sampling", "adaptive_threshold")}
        out["chosen"] = {**table, "min_psnr_fg_db": best["min_psnr_fg_db"], "mean_s_per_view": best["mean_s_per_view"],
                         "row": best["n"]}
        check = search.evaluate({**preset, "without_denoiser": table}, "preset+fb")
        out["preset_check"] = (f"row {check['n']}: denoise effective {check['denoise_effective']}, min foreground "
                               f"PSNR {check['min_psnr_fg_db']:.2f} dB, {check['mean_s_per_view']:.2f} s/view")
    return out


def row(r: dict) -> str:
    c = r["cycles"]
    adapt = f"{c['adaptive_threshold']:g}" if c["adaptive_sampling"] else "off"
    lp = f"{c['max_bounces']}/{c['diffuse_bounces']}/{c['glossy_bounces']}"
    per = " ".join(f"{s:5.1f}" for s in r["seconds_per_view"])
    fg = " ".join(f"{p['psnr_fg_db']:5.1f}" for p in r["psnr"])
    dn = "off"
    if c["denoise"]:  # quality / prefilter / guide passes, one letter each (H B F / A F N / N A R)
        dn = (c.get("denoise_quality", "HIGH")[0] + c.get("denoise_prefilter", "ACCURATE")[0]
              + {"RGB_ALBEDO_NORMAL": "N", "RGB_ALBEDO": "A", "RGB": "R"}[c.get("denoise_passes", "RGB_ALBEDO_NORMAL")])
    spp = str(c["samples"])
    if r.get("denoiser_missing"):  # asked for denoising, rendered cycles.without_denoiser instead
        spp, dn = f"{c['samples']}>{r['samples_effective']}", "none"
        fb = c.get("without_denoiser", {})
        adapt = f"{fb.get('adaptive_threshold', 0):g}" if fb.get("adaptive_sampling", True) else "off"
    return (f"{r['n']:>3} {r['stage']:<10} {spp:>5} {adapt:>6} {dn:>4} {lp:>8} "
            f"{'on' if c['persistent_data'] else 'off':>4} {c['tile_size']:>5} {c['threads'] or 'auto':>4} "
            f"{r['mean_s_per_view']:7.2f} {r['mean_render_cpu_s_per_view'] or 0:6.1f} "
            f"{r['cpu_utilisation'] or 0:4.2f}  [{per}]  {r['min_psnr_db']:6.2f} {r['min_psnr_fg_db']:6.2f} [{fg}] "
            f"{'ok' if r['ok'] else '--'}")


HEADER = (f"{'#':>3} {'stage':<10} {'spp':>5} {'adapt':>6} {'dn':>4} {'bounces':>8} {'pers':>4} {'tile':>5} "
          f"{'thr':>4} {'s/view':>7} {'cpu_s':>6} {'util':>4}  [s per view]  "
          f"{'PSNR':>6} {'fgPSNR':>6} [fg PSNR per view] >=40")
LEGEND = ("s/view: mean wall seconds per view (RGB + depth render + files); cpu_s: CPU seconds per view of the two "
          "Cycles renders, all threads;\nutil: cpu_s / (render wall s x threads), below ~0.9 when other work shares "
          "the cores; PSNR / fgPSNR: minimum over the views, whole image / foreground mask, dB; "
          "bounces: max/diffuse/glossy; adapt: adaptive threshold; dn: OpenImageDenoise quality (High/Balanced/"
          "Fast), prefilter (Accurate/Fast/None), guide passes (albedo+Normal, Albedo, Rgb only);\n"
          "spp 4>24, dn none: denoising asked for, but this Blender has no OpenImageDenoise: it rendered "
          "cycles.without_denoiser (24 samples) instead")


# ------------------------------------------------------------------------------------------ main

def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="smoke test: 2 views at 512x512, 256-sample reference, "
                                                         "smaller search")
    ap.add_argument("--out", type=Path, default=None, help="write the results as JSON")
    ap.add_argument("--work", type=Path, default=Path("/tmp/realy_render_speed"),
                    help="work folder: subdivided mesh, cached references, logs (default /tmp/realy_render_speed)")
    ap.add_argument("--data", type=Path, default=None,
                    help="menpo3d data folder with james.obj/.mtl/.jpg (default ../shared/anchors/menpo3d_data "
                         "relative to the repository, else realy_build.data.menpo3d_data_dir())")
    ap.add_argument("--mesh", type=Path, default=None, help="another textured OBJ to render instead of james")
    ap.add_argument("--subdivide", type=int, default=None,
                    help="midpoint subdivisions of the mesh (default 2 for james, 0 for --mesh)")
    ap.add_argument("--reference-views", type=int, default=None,
                    help="views with a reference render (default all: 5, --quick 2); PSNR is over these")
    ap.add_argument("--reference-samples", type=int, default=None, help="default 1024 (--quick 256)")
    ap.add_argument("--set", dest="overrides", action="append", default=None, metavar="KEY=VALUE",
                    help="config override for every render")
    ap.add_argument("--no-search", action="store_true",
                    help="time only the preset and Blender's defaults (the preset is the 'chosen' if it keeps 40 dB)")
    ap.add_argument("--fresh-reference", action="store_true", help="render the reference again even if cached")
    ap.add_argument("--noise-check", action="store_true",
                    help="render the reference's view 0 again with another seed to measure the reference's own noise")
    ap.add_argument("--repeat", type=int, default=1,
                    help="render every configuration N times and keep the fastest (timing noise on a shared machine)")
    ap.add_argument("--variant", action="append", default=[], metavar="KEY=VALUE[,KEY=VALUE]",
                    help="with --no-search: also time the preset with these cycles keys changed (repeatable), "
                         "e.g. --variant denoise_quality=FAST,samples=4")
    ap.add_argument("--defaults-views", type=int, default=0, metavar="N",
                    help="time Blender's defaults on the first N views only (default: all views)")
    ap.add_argument("--skip-defaults", action="store_true",
                    help="exploration only: do not time Blender's defaults (the ratio is then not reported)")
    ap.add_argument("--keep-renders", action="store_true", help="keep every configuration's images in the work folder")
    ap.add_argument("--blender", type=Path, default=None, metavar="BINARY",
                    help="render with this Blender binary (e.g. Debian's /usr/bin/blender 3.4) instead of the bpy "
                         "wheel; the reference is then that Blender's own")
    ap.add_argument("--without-denoiser", action="store_true",
                    help="instead of the search: the fewest samples that keep 40 dB without denoising (for "
                         "cycles.without_denoiser, used by Blenders without OpenImageDenoise), samples "
                         f"{WITHOUT_DENOISER_GRID} upwards, then the adaptive threshold at that count, then the preset "
                         "as a Blender without OpenImageDenoise renders it with the count found")
    ap.add_argument("--signal-latency", action="store_true",
                    help="instead of the search: seconds from SIGTERM, sent 2 s into a long Cycles render, to the "
                         "exit of realy-render, and of the same render behind Python's signal handler alone")
    ap.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--handler-only-worker", default=None, help=argparse.SUPPRESS)
    return ap


def find_data(arg: Path | None) -> Path:
    if arg is not None:
        if not (arg / "james.obj").is_file():
            print(f"render_speed: error: {arg} has no james.obj (menpo3d's data folder: james.obj, james.obj.mtl, "
                  "james.jpg)", file=sys.stderr)
            raise SystemExit(2)
        return arg
    if (DEFAULT_DATA / "james.obj").is_file():
        return DEFAULT_DATA
    try:
        from realy_build.data import menpo3d_data_dir
        return menpo3d_data_dir()
    except Exception as exc:  # noqa: BLE001 - any failure: the same message
        print(f"render_speed: error: menpo3d's data (james.obj, james.obj.mtl, james.jpg) is not in {DEFAULT_DATA} "
              f"and could not be fetched ({exc}); pass --data DIR or --mesh SCAN.obj", file=sys.stderr)
        raise SystemExit(2) from None


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.worker:
        return _worker(args.worker)
    if args.handler_only_worker:
        return _handler_only_worker(json.loads(args.handler_only_worker))
    if args.signal_latency:
        return signal_latency(args)
    t_start = time.perf_counter()
    machine = machine_info()
    args.work.mkdir(parents=True, exist_ok=True)
    quick = args.quick
    if args.mesh is not None:
        if not args.mesh.is_file():
            print(f"render_speed: error: mesh {args.mesh} not found", file=sys.stderr)
            return 2
        src, levels = args.mesh, args.subdivide if args.subdivide is not None else 0
        base = list(args.overrides or [])
    else:
        src = find_data(args.data) / "james.obj"
        levels = args.subdivide if args.subdivide is not None else 2
        base = list(args.overrides or [])
    if quick:
        base = QUICK_OVERRIDES + base
    n_views = 2 if quick else 5
    n_ref = min(args.reference_views or n_views, n_views)
    ref_samples = args.reference_samples or (256 if quick else 1024)
    mesh = prepare_mesh(src, args.work, levels)
    m = read_obj(mesh)
    print(f"scene: {mesh} ({m.n_vertices:,} vertices, {m.n_faces:,} triangles, texture {m.mtllib or 'none'})",
          flush=True)
    if m.n_faces < 100_000:
        print(f"render_speed: note: {m.n_faces:,} triangles, fewer than the 100k of the acceptance item", flush=True)
    cfg = load_config("realy", base)
    W, H = cfg["image"]["width"], cfg["image"]["height"]
    print(f"views: {n_views} at {W}x{H} (fx {cfg['camera']['fx']:g}), seed 0; overrides {base}", flush=True)
    preset = {k: v for k, v in cfg["cycles"].items()}

    runner = Runner(args, mesh, base, n_views)
    spec = {"query_defaults": True, "result": str(args.work / "logs" / "defaults.json")}
    defaults_raw = runner._call(spec, "blender-defaults")
    blender = defaults_raw["blender"]
    print(f"Blender {blender} factory Cycles settings (RNA defaults):", flush=True)
    for k, v in defaults_raw.items():
        if k != "blender":
            print(f"  {k} = {v}", flush=True)
    defaults_cycles = {**preset, **defaults_as_cycles(defaults_raw)}

    ref_dir, ref_info = get_reference(runner, args, preset, blender, mesh, n_ref, ref_samples)

    noise = None
    if args.noise_check:  # the reference's own noise: view 0 once more with another Cycles seed
        d2, _ = get_reference(runner, args, preset, blender, mesh, 1, ref_samples, REF_SEED + 1, "noise-check")
        p = score(d2, ref_dir, 1)[0]
        noise = {"psnr_between_two_references_fg_db": p["psnr_fg_db"], "psnr_between_two_references_db": p["psnr_db"],
                 "reference_noise_psnr_fg_db": round(p["psnr_fg_db"] + 10 * math.log10(2), 2), "view": "view_00",
                 "note": "two references with independent noise differ by twice the noise variance of one: a "
                         "noise-free image would score about reference_noise_psnr_fg_db against the reference"}
        print(f"noise check: view_00 of two {ref_samples}-sample references (seeds {REF_SEED}, {REF_SEED + 1}): "
              f"foreground PSNR {p['psnr_fg_db']:.2f} dB -> a noise-free image would score "
              f"~{noise['reference_noise_psnr_fg_db']:.1f} dB against the reference", flush=True)

    search = Search(runner, ref_dir, n_ref, args.keep_renders, args.repeat)
    print("\n" + HEADER, flush=True)
    start = {**preset}
    fallback = None
    if args.without_denoiser:
        fallback = without_denoiser_search(search, start)
        args.skip_defaults = True
    else:
        cur = search.evaluate(start, "preset")
    samples_grid = [4, 8, 16, 32, 64, 128]
    if args.without_denoiser:
        pass
    elif args.no_search:
        for text in args.variant:
            v = dict(parse_override(f"cycles.{kv}") for kv in text.split(","))
            search.evaluate({**start, **{k.split(".", 1)[1]: x for k, x in v.items()}}, "variant")
    elif quick:  # samples with and without denoising, then light paths and persistent data
        cur = search.sweep_samples(cur, [16, 32, 64], "samples")
        cur = search.choice(cur, [{"denoise": not cur["cycles"]["denoise"], "samples": 64}], "denoise")
        cur = search.choice(cur, [{"max_bounces": 2, "diffuse_bounces": 1, "glossy_bounces": 1}], "bounces")
        cur = search.choice(cur, [{"persistent_data": not cur["cycles"]["persistent_data"]}], "persistent")
    else:
        for rnd in (1, 2):
            before = cur["id"]
            cur = search.sweep_samples(cur, samples_grid, f"samples{rnd}")
            if rnd == 1:  # denoising toggled: its own samples sweep from the top of the grid down (once)
                alt = {**cur["cycles"], "denoise": not cur["cycles"]["denoise"], "samples": samples_grid[-1]}
                cur = search.best_of([cur, search.sweep_samples(search.evaluate(alt, "denoise"), samples_grid,
                                                                "denoise")], cur)
            if cur["cycles"]["denoise"]:  # the denoiser's own cost (5-6 s of a 1024 x 1024 view at HIGH)
                oidn = [{"denoise_quality": q} for q in ("BALANCED", "FAST")]
                oidn += [{"denoise_prefilter": p} for p in ("FAST", "NONE")]
                oidn += [{"denoise_passes": p} for p in ("RGB_ALBEDO", "RGB")]
                cur = search.choice(cur, oidn, f"oidn{rnd}")
                cur = search.sweep_samples(cur, samples_grid, f"samples{rnd}b")
            thr = [{"adaptive_sampling": True, "adaptive_threshold": t} for t in (0.01, 0.02, 0.05)]
            cur = search.choice(cur, thr + [{"adaptive_sampling": False}], f"adaptive{rnd}")
            cur = search.choice(cur, [dict(zip(("max_bounces", "diffuse_bounces", "glossy_bounces"), lp))
                                      for lp in LIGHT_PATHS], f"bounces{rnd}")
            if cur["id"] == before:
                break
        cur = search.choice(cur, [{"persistent_data": not cur["cycles"]["persistent_data"]}], "persistent")
        cur = search.choice(cur, [{"tile_size": t} for t in (256, 2048)], "tile")
        cur = search.choice(cur, [{"threads": t} for t in (1, 2)], "threads")
    tried = [search.tried[c] for c in search.order]
    ok = [r for r in tried if r["ok"] and (not args.without_denoiser or r["stage"] == "no-denoiser")]
    chosen = min(ok, key=lambda r: r["mean_s_per_view"]) if ok else None

    print("\nBlender's default Cycles settings on the same scene and views, then the chosen settings again:",
          flush=True)
    dflt_rec = None
    if not args.skip_defaults:
        keep = search.runner
        if args.defaults_views:  # Blender's defaults take minutes per view: time them on the first N views
            search.runner = Runner(args, mesh, runner.base, min(args.defaults_views, n_views))
        dflt_rec = search.evaluate(defaults_cycles, "defaults", extra=True)
        search.runner = keep
    again = search.evaluate(chosen["cycles"], "chosen", extra=True) if chosen and not args.without_denoiser else None

    total = time.perf_counter() - t_start
    print("\n" + HEADER)
    for r in tried:
        print(row(r))
    if dflt_rec:
        print(row(dflt_rec) + "   <- Blender defaults")
    if again:
        print(row(again) + f"   <- #{chosen['n']} again, after the defaults")
    print(LEGEND)
    summary = {"benchmark": "render_speed", "quick": quick, "machine": {**machine, "blender": blender,
                                                                        "load_avg_at_end": [round(x, 2) for x in
                                                                                            os.getloadavg()]},
               "scene": {"mesh": str(mesh), "source": str(src), "subdivisions": levels, "vertices": m.n_vertices,
                         "triangles": m.n_faces, "width": W, "height": H, "views": n_views, "seed": 0,
                         "overrides": base},
               "criterion": f"min over the reference views of the foreground PSNR (8-bit RGB, view_NN_mask.png) "
                            f">= {PSNR_MIN_DB} dB; the whole-image PSNR (black background included) is higher",
               "reference": {**ref_info, "dir": str(ref_dir)},
               "blender_defaults_rna": defaults_raw, "configurations": tried, "blender_defaults": dflt_rec,
               "chosen": chosen, "chosen_again": again, "reference_noise": noise, "total_run_s": round(total, 1),
               "without_denoiser": fallback}
    if args.without_denoiser:
        if fallback and fallback["chosen"]:
            c = fallback["chosen"]
            print(f"\nwithout a denoiser (Blender {blender}): the fewest samples keeping {PSNR_MIN_DB:g} dB: "
                  f"[cycles.without_denoiser] samples = {c['samples']}, adaptive_sampling = "
                  f"{_toml(c['adaptive_sampling'])}, adaptive_threshold = {_toml(c['adaptive_threshold'])} "
                  f"(min foreground PSNR {c['min_psnr_fg_db']:.2f} dB, "
                  f"{c['mean_s_per_view']:.2f} s/view); the preset rendered so: {fallback['preset_check']}")
        else:
            print(f"\nwithout a denoiser: no sample count of {WITHOUT_DENOISER_GRID} reached {PSNR_MIN_DB:g} dB")
    elif chosen:
        # the chosen settings' seconds: the mean of its search run and its run right after the defaults
        chosen_s = (chosen["mean_s_per_view"] + again["mean_s_per_view"]) / 2
        ratio = dflt_rec["mean_s_per_view"] / chosen_s if dflt_rec else float("nan")
        summary["chosen_mean_s_per_view"] = round(chosen_s, 3)
        summary["ratio_defaults_over_chosen"] = round(ratio, 2)
        summary["target_s_per_view"] = TARGET_S_PER_VIEW
        summary["target_met"] = bool(chosen_s <= TARGET_S_PER_VIEW) if not quick else None
        c = chosen["cycles"]
        print(f"\nchosen (#{chosen['n']}): " + " ".join(f"cycles.{k}={_toml(c[k])}" for k in KEYS))
        print(f"  {chosen_s:.2f} s/view (search run {chosen['mean_s_per_view']:.2f}, again "
              f"{again['mean_s_per_view']:.2f}), min foreground PSNR {chosen['min_psnr_fg_db']:.2f} dB "
              f"(whole image {chosen['min_psnr_db']:.2f} dB)"
              + ("" if quick else f"; target <= {TARGET_S_PER_VIEW:g} s/view "
                                  f"{'met' if summary['target_met'] else 'NOT met'}"))
        if dflt_rec:
            print(f"Blender defaults: {dflt_rec['mean_s_per_view']:.2f} s/view (min foreground PSNR "
                  f"{dflt_rec['min_psnr_fg_db']:.2f} dB); defaults / chosen = {ratio:.1f}x")
    else:
        print(f"\nno configuration reached {PSNR_MIN_DB} dB")
    print(f"total run time {total / 60:.1f} min (reference {'cached' if ref_info['cached'] else 'rendered'})")
    write_results(args.out, summary)
    if args.out:
        print(f"results -> {args.out}")
    return 0


if __name__ == "__main__":  # also `blender -b -P benchmarks/render_speed.py -- ARGS` (the --blender workers)
    sys.exit(main(sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else None))
