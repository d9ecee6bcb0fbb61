"""Speed of the Blender add-on on large meshes (issue 14), with Blender's own OBJ importer as the baseline.

    .venv/bin/python benchmarks/addon_speed.py [--json out.json]          (bpy 5.0.1 wheel)
    blender -b --factory-startup -P benchmarks/addon_speed.py -- [--json out.json]   (Debian's 3.4)

Measured, each the median of ``--repeat`` runs in a fresh empty scene:

* importing a 200,000-vertex scan (OBJ, 398,000 triangles, 1,000 unused vertices first as scanners
  leave them) with ``realy.import_mesh`` against ``wm.obj_import`` (which drops the unused vertices
  and so renumbers all the others: the script checks both for vertex order);
* the heat-map of a 100,000-vertex error map (``realy.load_error_map`` of a PLY: reading, checking
  and colouring) and the recolouring alone (the max-mm slider);
* ``realy.load_masks`` and ``realy.save_masks`` of the four regions (30,000 vertices each) and two
  cavity sets on the 200,000-vertex scan.

The meshes are made here (a bumpy closed surface of a grid of vertices), so the script needs no data.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.append(str(ROOT / "blender_addon"))
sys.path.append(str(ROOT / "benchmarks"))

import bpy  # noqa: E402
import numpy as np  # noqa: E402

TARGETS_S = {"import_200k": 2.0, "heat_map_100k": 0.5, "masks_load_200k": 1.0, "masks_save_200k": 1.0}


def surface(rows: int, cols: int, unused: int = 0):
    """A closed bumpy tube of ``rows * cols`` vertices (after ``unused`` stray vertices) and its triangles."""
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, cols, endpoint=False), np.linspace(-1, 1, rows), indexing="xy")
    r = 80 + 4 * np.sin(5 * u) * np.cos(7 * v)
    V = np.stack([r * np.cos(u), 120 * v, r * np.sin(u)], axis=-1).reshape(-1, 3)
    i = np.arange(rows - 1)[:, None] * cols
    j = np.arange(cols)[None, :]
    a, b = i + j, i + (j + 1) % cols
    c, d = a + cols, b + cols
    T = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)])
    if unused:
        V = np.concatenate([np.full((unused, 3), 500.0) + np.arange(unused)[:, None], V])
        T = T + unused
    return V, T


def timed(fn, repeat: int) -> tuple[float, list[float]]:
    times = []
    for _ in range(repeat):
        bpy.ops.wm.read_homefile(use_empty=True)
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), [round(t, 3) for t in times]


def main(argv: list[str]) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--json", type=Path, help="write the results here")
    p.add_argument("--repeat", type=int, default=5)
    args = p.parse_args(argv)

    import addon_utils

    addon_utils.enable("realy_blender", default_set=True, handle_error=None)
    from _machine import machine_info
    from realy_blender import meshdata
    from realy_blender.errormap_ops import paint_heat_map
    from realy_blender.realy_build.core.maskfiles import TemplateMasks, save_template_masks
    from realy_blender.realy_build.core.mesh import Mesh
    from realy_blender.realy_build.core.obj import write_obj
    from realy_blender.realy_build.core.ply import write_ply

    out: dict = {"machine": machine_info(), "blender": bpy.app.version_string, "repeat": args.repeat}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        V, T = surface(400, 500, unused=1000)
        scan = tmp / "scan.obj"
        write_obj(scan, Mesh(V, T))
        out["scan"] = {"vertices": len(V), "triangles": len(T), "obj_mb": round(scan.stat().st_size / 1e6, 1)}

        ours, ours_runs = timed(lambda: bpy.ops.realy.import_mesh(filepath=str(scan)), args.repeat)
        obj = bpy.context.view_layer.objects.active
        kept = len(obj.data.vertices) == len(V) and np.abs(meshdata.vertices_of(obj) - V).max() < 1e-3
        if hasattr(bpy.ops.wm, "obj_import"):
            base, base_runs = timed(lambda: bpy.ops.wm.obj_import(filepath=str(scan), forward_axis="Y", up_axis="Z"),
                                    args.repeat)
            imp = bpy.context.selected_objects[0]
            n_base = len(imp.data.vertices)
            base_kept = n_base == len(V) and np.abs(meshdata.vertices_of(imp) - V).max() < 1e-3
        else:  # Blender 3.4 has the old Python importer only under another name
            base, base_runs = timed(lambda: bpy.ops.import_scene.obj(filepath=str(scan), axis_forward="Y", axis_up="Z",
                                                                     split_mode="OFF"), args.repeat)
            imp = bpy.context.selected_objects[0]
            n_base = len(imp.data.vertices)
            base_kept = n_base == len(V) and np.abs(meshdata.vertices_of(imp) - V).max() < 1e-3
        out["import_200k"] = {"realy_import_mesh_s": round(ours, 3), "runs": ours_runs, "vertex_order_kept": bool(kept),
                              "baseline_blender_obj_import_s": round(base, 3), "baseline_runs": base_runs,
                              "baseline_vertices": n_base, "baseline_vertex_order_kept": bool(base_kept)}

        V2, T2 = surface(200, 500)
        err = np.random.default_rng(0).gamma(2.0, 0.8, len(V2))
        ply = tmp / "nose.ply"
        write_ply(ply, Mesh(V2, T2), vertex_scalars={"error_mm": err})
        mesh_ply = tmp / "region.obj"
        write_obj(mesh_ply, Mesh(V2, T2), precision=9)

        def heat():
            bpy.ops.realy.import_mesh(filepath=str(mesh_ply))
            t0 = time.perf_counter()
            bpy.ops.realy.load_error_map(filepath=str(ply))
            return time.perf_counter() - t0

        heat_times = []
        recolour = []
        for _ in range(args.repeat):
            bpy.ops.wm.read_homefile(use_empty=True)
            heat_times.append(heat())
            o = bpy.context.view_layer.objects.active
            t0 = time.perf_counter()
            paint_heat_map(o, 2.0)
            recolour.append(time.perf_counter() - t0)
        out["heat_map_100k"] = {"vertices": len(V2), "load_error_map_s": round(statistics.median(heat_times), 3),
                                "runs": [round(t, 3) for t in heat_times],
                                "recolour_s": round(statistics.median(recolour), 3)}

        n = len(V)
        rng = np.random.default_rng(1)
        order = rng.permutation(n)
        regions = {r: np.sort(order[k * 30000:(k + 1) * 30000]) for k, r in enumerate(("nose", "mouth", "forehead",
                                                                                          "cheek"))}
        cavities = {"eyeballs": np.sort(order[120000:122000]), "nostrils": np.sort(order[122000:123000])}
        masks = tmp / "masks"
        save_template_masks(TemplateMasks(regions, cavities, n_vertices=n), masks)
        loads, saves = [], []
        for k in range(args.repeat):
            bpy.ops.wm.read_homefile(use_empty=True)
            bpy.ops.realy.import_mesh(filepath=str(scan))
            t0 = time.perf_counter()
            bpy.ops.realy.load_masks(directory=str(masks))
            loads.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            bpy.ops.realy.save_masks(directory=str(tmp / f"saved{k}"))
            saves.append(time.perf_counter() - t0)
        from realy_blender.realy_build.core.maskfiles import load_template_masks

        back = load_template_masks(tmp / "saved0", n_vertices=n)
        same = all(np.array_equal(back.regions[r], regions[r]) for r in regions)
        out["masks_200k"] = {"regions": {r: len(i) for r, i in regions.items()},
                             "load_s": round(statistics.median(loads), 3), "load_runs": [round(t, 3) for t in loads],
                             "save_s": round(statistics.median(saves), 3), "save_runs": [round(t, 3) for t in saves],
                             "round_trip_identical": bool(same)}
    figures = {"import_200k": out["import_200k"]["realy_import_mesh_s"],
               "heat_map_100k": out["heat_map_100k"]["load_error_map_s"],
               "masks_load_200k": out["masks_200k"]["load_s"], "masks_save_200k": out["masks_200k"]["save_s"]}
    out["targets_s"] = TARGETS_S
    out["met"] = {k: figures[k] <= TARGETS_S[k] for k in TARGETS_S}
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=1, default=str))
    print(json.dumps(out, indent=1, default=str))
    return out


if __name__ == "__main__":
    argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
    result = main(argv)
    sys.stdout.flush()
    if bpy.app.background and "--" in sys.argv:  # inside blender -b -P: leave without the interactive session
        sys.exit(0 if all(result["met"].values()) else 1)
