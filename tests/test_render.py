"""Rendering: cameras, views, depth, projection, versions and bad input, with real Blender.

The scene is the real textured head scan of menpo3d (james: OBJ + MTL + JPEG, millimetres),
rendered through REALY's camera (1024 x 1024, fx = fy = 2500) with few samples: the checks are on
geometry, which does not depend on the sample count. Tests that need bpy skip without it; the
Blender 3.4 comparison skips without a ``blender`` binary (scripts/setup.sh installs Debian's).
"""

from __future__ import annotations

import contextlib
import io
import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from realy_build.core import exr, png
from realy_build.core.camera import Camera, intrinsics, look_at
from realy_build.core.errors import InputError
from realy_build.core.obj import read_obj, write_obj
from realy_build.core.transforms import rotation_angle_deg
from realy_build.render_config import load_config
from realy_build.rendering.plan import plan_views

ROOT = Path(__file__).resolve().parents[1]
ANCHOR_MENPO = Path(__file__).resolve().parents[2] / "shared" / "anchors" / "menpo3d_data"
FAST = ["cycles.samples=4", "cycles.denoise=false", "cycles.adaptive_sampling=false"]
SMALL = ["image.width=256", "image.height=256", "camera.fx=625.0", "camera.fy=625.0", "camera.cx=128.0",
         "camera.cy=128.0", "output.crop_size=128"]


@pytest.fixture(scope="module")
def james_dir(menpo_dir) -> Path:
    return menpo_dir


@pytest.fixture(scope="module")
def james(james_dir):
    return read_obj(james_dir / "james.obj")


def _rng_camera(seed=0):
    rng = np.random.default_rng(seed)
    K = intrinsics(2500.0, 2500.0, 512.0, 512.0)
    return look_at(K, 1024, 1024, rng.normal(size=3) * 300 + [0, 0, 600], rng.normal(size=3) * 5, [0, 1, 0])


# --------------------------------------------------------------------------------- no Blender

def test_camera_formulas_round_trip_exactly():
    for seed in range(5):
        cam = _rng_camera(seed)
        b = cam.blender_intrinsics()
        back = Camera.from_blender(b["lens"], b["sensor_width"], b["shift_x"], b["shift_y"], 1024, 1024,
                                   *cam.blender_pose())
        np.testing.assert_allclose(cam.blender_matrix_world()[:3, :3] @ np.diag([1, -1, -1]), cam.R.T, atol=1e-12)
        np.testing.assert_allclose(back.K, cam.K, atol=1e-9)
        np.testing.assert_allclose(back.R, cam.R, atol=1e-9)
        np.testing.assert_allclose(back.t, cam.t, atol=1e-9)
    # REALY's intrinsics are exact in Blender's float32 (lens 87.890625 mm, shift -2^-11)
    assert b["lens"] == 87.890625 and b["shift_x"] == -2.0 ** -11 and b["shift_y"] == 2.0 ** -11


def test_look_at_keeps_up_up_and_right_right(james):
    """A camera on +z looking at the origin with up = +y sees +y above and +x to the right (no
    180-degree turn); james (y up, looking along +z) comes out upright in the frontal view."""
    cam = look_at(intrinsics(100.0, 100.0, 50.0, 50.0), 100, 100, np.array([0.0, 0.0, 10.0]), np.zeros(3),
                  np.array([0.0, 1.0, 0.0]))
    uv, _ = cam.project(np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]))
    assert uv[0, 1] < 50 - 5 and abs(uv[0, 0] - 50) < 1e-9  # up is up the image
    assert uv[1, 0] > 50 + 5 and abs(uv[1, 1] - 50) < 1e-9  # +x is to the right
    assert np.linalg.det(cam.R) == pytest.approx(1.0)
    from realy_build.core.keypoints import read_ljson

    front = plan_views(james, load_config("realy"), 0)[0]["camera"]
    lm = read_ljson(Path(james.path).with_name("james.ljson"))
    uv, _ = front.project(lm)
    assert uv[36:48, 1].mean() < uv[48:68, 1].mean() - 100  # eyes above the mouth
    assert uv[42:48, 0].mean() > uv[36:42, 0].mean() + 100  # the subject's left eye on the image's right


def test_crop_camera_maps_points_like_the_resampling():
    cam = _rng_camera(1)
    pts = np.random.default_rng(2).normal(size=(20, 3)) * 40
    uv, _ = cam.project(pts)
    x0, y0, side = 100.25, 80.5, 900.0
    uv2, _ = cam.cropped(x0, y0, side, 512).project(pts)
    # x0, y0 are the window's outer edge in the image's own coordinates (pixel centres on
    # integers, so the image's left edge is -0.5); the crop's pixel centres are on integers too
    np.testing.assert_allclose(uv2[:, 0], (uv[:, 0] - x0) * 512 / side - 0.5, atol=1e-9)
    np.testing.assert_allclose(uv2[:, 1], (uv[:, 1] - y0) * 512 / side - 0.5, atol=1e-9)


def test_views_within_the_angle_limit_and_seeded(james):
    cfg = load_config("realy", FAST)
    views = plan_views(james, cfg, seed=3)
    assert [v["kind"] for v in views] == ["frontal"] + ["random"] * 4
    front = views[0]["camera"]
    angles = [rotation_angle_deg(v["camera"].R, front.R) for v in views[1:]]
    assert all(5.0 - 1e-6 <= a < 20.0 for a in angles), angles
    again = plan_views(james, cfg, seed=3)
    other = plan_views(james, cfg, seed=4)
    for a, b in zip(views, again):
        assert np.array_equal(a["camera"].R, b["camera"].R) and np.array_equal(a["camera"].t, b["camera"].t)
        assert a["lights"] == b["lights"]
    assert all(not np.allclose(a["camera"].R, b["camera"].R) for a, b in zip(views[1:], other[1:]))
    # the frontal camera: the mesh spans the configured fraction of the image
    uv, z = front.project(james.vertices)
    assert (z > 0).all()
    span = max(np.ptp(uv[:, 0]), np.ptp(uv[:, 1])) / 1024
    assert abs(span - cfg["camera"]["fill"]) < 1e-3
    # many seeds: never beyond the limit, and the roll stays small
    for seed in range(30):
        for v in plan_views(james, cfg, seed)[1:]:
            assert rotation_angle_deg(v["camera"].R, front.R) < 20.0


@pytest.mark.parametrize("override, needle", [
    ("camera.fx=-2500.0", "'camera.fx'"),
    ("views.max_angle_deg=95.0", "'views.max_angle_deg'"),
    ('lights.presets=["disco"]', "unknown preset 'disco'"),
    ("cycles.samplez=4", "unknown key 'cycles.samplez'"),
    ("image.width=1.5", "'image.width'"),
])
def test_invalid_config_values_name_the_key(override, needle):
    with pytest.raises(InputError) as err:
        load_config("realy", [override])
    # a value from --set names the --set (since issue 13), one from a file names the file
    assert needle in str(err.value) and f"--set {override}:" in str(err.value) and "\n" not in str(err.value)


def test_unknown_preset_is_named():
    with pytest.raises(InputError, match="unknown render preset 'fancy'"):
        load_config("fancy")


# ------------------------------------------------------------------------------ real rendering

@pytest.fixture(scope="module")
def bpy_mod():
    return pytest.importorskip("bpy")


def _markers(mesh, cam: Camera, n=6, radius=1.0):
    """Emissive green spheres just in front of the surface at front-facing, visible vertices."""
    from realy_build.core.geometry import vertex_normals

    normals = vertex_normals(mesh.vertices, mesh.faces)
    uv, z = cam.project(mesh.vertices)
    facing = normals @ (-cam.R[2]) > 0.85
    cell = np.floor(uv / 16).astype(int)
    front = np.zeros(len(z), dtype=bool)
    key = cell[:, 0] * 100000 + cell[:, 1]
    order = np.lexsort((z, key))
    first = np.r_[True, key[order][1:] != key[order][:-1]]
    front[order[first]] = True  # the nearest vertex of each 16-px cell
    cand = np.flatnonzero(facing & front)
    centre = uv[cand].mean(axis=0)
    cand = cand[np.linalg.norm(uv[cand] - centre, axis=1) < 250]
    pick = cand[np.linspace(0, len(cand) - 1, n).astype(int)]
    return [(mesh.vertices[i] + normals[i] * radius * 1.6, radius, (0.0, 1.0, 0.0)) for i in pick]


@pytest.fixture(scope="module")
def rendered(bpy_mod, james, james_dir, tmp_path_factory):
    from realy_build.rendering.views import render_subject

    cfg = load_config("realy", FAST)
    front = plan_views(james, cfg, 0)[0]["camera"]
    markers = _markers(james, front)
    out = tmp_path_factory.mktemp("render") / "james"
    with contextlib.redirect_stderr(io.StringIO()):
        manifest = render_subject(james_dir / "james.obj", out, cfg, 0, markers=markers, quiet=True)
    return out, manifest, markers


@pytest.mark.slow
def test_outputs_and_manifest(rendered):
    out, manifest, _ = rendered
    assert len(manifest["views"]) == 5
    disk = json.loads((out / "views.json").read_text())
    assert disk["views"][0]["K"] == [[2500.0, 0.0, 512.0], [0.0, 2500.0, 512.0], [0.0, 0.0, 1.0]]
    for v in disk["views"]:
        rgb = png.read_png(out / v["rgb"])
        mask = png.read_png(out / v["mask"]) > 0
        depth = exr.read_exr(out / v["depth"])["Y"]
        assert rgb.shape == (1024, 1024, 3) and depth.dtype == np.float32 and depth.shape == (1024, 1024)
        assert np.array_equal(mask, depth > 0)
        assert 0.2 < mask.mean() < 0.8
        near = mask.copy()  # the RGB render's 1.5 px filter spreads the silhouette by a pixel or two
        for dy in range(-2, 3):
            for dx in range(-2, 3):
                near |= np.roll(mask, (dy, dx), axis=(0, 1))
        assert rgb[~near].max() == 0 and rgb[mask].mean() > 40  # black background, lit face
        cam = json.loads((out / v["camera"]).read_text())
        assert "pixel_centres" in cam["conventions"] and "planar" in cam["conventions"]["depth"]
        assert json.loads((out / v["light"]).read_text())["lights"]
    assert not list(out.parent.glob(".james.partial-*"))
    crop = json.loads((out / "crop512" / "views.json").read_text())
    assert len(crop["views"]) == 5 and png.read_png(out / "crop512" / crop["views"][0]["rgb"]).shape == (512, 512, 3)
    # OpenCV reads the depth too, identically
    import os

    os.environ["OPENCV_IO_ENABLE_OPENEXR"] = "1"
    cv2 = pytest.importorskip("cv2")
    d_cv = cv2.imread(str(out / disk["views"][1]["depth"]), cv2.IMREAD_UNCHANGED)
    assert np.array_equal(d_cv, exr.read_exr(out / disk["views"][1]["depth"])["Y"])


@pytest.mark.slow
def test_camera_round_trip_through_blender(bpy_mod, rendered):
    """K, R, t -> Blender camera object -> K, R, t. The recorded cameras are those Blender holds
    (float32 parameters), so they come back to 1e-9; any other camera comes back to float32 only."""
    from realy_build.rendering.scene import blender_camera, set_camera

    bpy = bpy_mod
    out, manifest, _ = rendered
    cam_obj = bpy.data.objects["camera"]
    for v in manifest["views"]:
        cam = Camera.from_json(v)
        set_camera(bpy, cam_obj, cam)
        back = blender_camera(cam_obj)
        for a, b in ((back.K, cam.K), (back.R, cam.R), (back.t, cam.t)):
            assert np.abs(a - b).max() < 1e-9
    raw = _rng_camera(3)
    set_camera(bpy, cam_obj, raw)
    back = blender_camera(cam_obj)
    assert 0 < np.abs(back.t - raw.t).max() < 1e-3 * np.abs(raw.t).max()


@pytest.mark.slow
def test_depth_backprojects_onto_the_mesh(rendered, james):
    from realy_build.core.geometry import SurfaceQuery

    out, manifest, markers = rendered
    surface = SurfaceQuery(james.vertices, james.faces)
    medians = []
    for sub in ("", "crop512"):
        views = json.loads((out / sub / "views.json").read_text())["views"]
        for v in views:
            cam = Camera.from_json(v)
            depth = exr.read_exr(out / sub / v["depth"])["Y"]
            pts = cam.backproject(depth)
            zs = depth[depth > 0].astype(np.float64)
            near_marker = np.zeros(len(pts), dtype=bool)
            for xyz, r, _ in markers:
                near_marker |= np.linalg.norm(pts - np.asarray(xyz), axis=1) < 3 * r
            d = surface.closest(pts[~near_marker]).distances
            footprint = zs[~near_marker] / cam.K[0, 0]  # a pixel's size on the surface
            medians.append(float(np.median(d / footprint)))
            assert np.median(d / footprint) < 0.01, (sub, v["name"], np.median(d / footprint))
            assert np.quantile(d / footprint, 0.95) < 0.1
    print(f"\ndepth back-projection: median distance to the mesh / pixel footprint per view {np.round(medians, 5)}")


@pytest.mark.slow
def test_markers_appear_where_the_camera_projects_them(rendered):
    out, manifest, markers = rendered
    centres = np.array([m[0] for m in markers])
    offsets = []
    for v in manifest["views"]:
        cam = Camera.from_json(v)
        rgb = png.read_png(out / v["rgb"]).astype(np.float64)
        green = np.clip(rgb[:, :, 1] - np.maximum(rgb[:, :, 0], rgb[:, :, 2]) - 20, 0, None)
        uv, _ = cam.project(centres)
        found = 0
        for u, w in uv:
            u0, v0 = int(round(u)), int(round(w))
            win = green[v0 - 10:v0 + 11, u0 - 10:u0 + 11]
            if win.sum() < 100:  # hidden in this view
                continue
            vv, uu = np.mgrid[v0 - 10:v0 + 11, u0 - 10:u0 + 11]
            cu, cv = (win * uu).sum() / win.sum(), (win * vv).sum() / win.sum()
            offsets.append(float(np.hypot(cu - u, cv - w)))
            assert offsets[-1] < 0.5, (v["name"], cu - u, cv - w)
            found += 1
        assert found >= 4, v["name"]
    print(f"\nmarkers: {len(offsets)} found over {len(manifest['views'])} views, offset from the projection "
          f"mean {np.mean(offsets):.3f} px, max {np.max(offsets):.3f} px")


@pytest.mark.slow
def test_same_seed_same_images(bpy_mod, james_dir, tmp_path):
    from realy_build.rendering.views import render_subject

    cfg = load_config("realy", FAST + SMALL + ["views.random=1"])
    with contextlib.redirect_stderr(io.StringIO()):
        render_subject(james_dir / "james.obj", tmp_path / "a", cfg, 5, quiet=True)
        render_subject(james_dir / "james.obj", tmp_path / "b", cfg, 5, quiet=True)
    for name in ("view_01_rgb.png", "view_01_depth.exr", "view_01_camera.json", "crop128/view_01_rgb.png"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes(), name


@pytest.mark.slow
def test_blender_34_and_bpy_50_agree(bpy_mod, james_dir, tmp_path):
    """`blender -b -P realy_build/render.py` (Debian's Blender) and the bpy wheel: the same camera
    JSON, mask and depth to float precision."""
    blender = shutil.which("blender")
    if blender is None:
        pytest.skip("no `blender` binary on PATH (scripts/setup.sh installs Debian's)")
    from realy_build.rendering.cli import main

    args = ["--mesh", str(james_dir / "james.obj"), "--config", "realy", "--seed", "2", "--quiet"]
    for o in FAST + SMALL + ["views.random=1"]:
        args += ["--set", o]
    run = subprocess.run([blender, "-b", "--factory-startup", "-P", str(ROOT / "realy_build" / "render.py"), "--",
                          *args, "--out", str(tmp_path / "cli")], capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-2000:]
    with contextlib.redirect_stderr(io.StringIO()):
        assert main([*args, "--out", str(tmp_path / "wheel")]) == 0
    a = json.loads((tmp_path / "cli" / "views.json").read_text())
    b = json.loads((tmp_path / "wheel" / "views.json").read_text())
    assert a["blender"].startswith(("3.", "4.")) and b["blender"].startswith("5.")
    for va, vb in zip(a["views"], b["views"]):
        ca = json.loads((tmp_path / "cli" / va["camera"]).read_text())
        cb = json.loads((tmp_path / "wheel" / vb["camera"]).read_text())
        assert ca.keys() == cb.keys() and ca["conventions"] == cb["conventions"]
        for key in ("K", "R", "t"):  # the same float32 camera; float64 arithmetic may differ in the last bit
            np.testing.assert_allclose(ca[key], cb[key], rtol=1e-12, atol=1e-12)
        da = exr.read_exr(tmp_path / "cli" / va["depth"])["Y"]
        db = exr.read_exr(tmp_path / "wheel" / vb["depth"])["Y"]
        both = (da > 0) & (db > 0)
        assert ((da > 0) != (db > 0)).mean() < 1e-4
        assert (np.abs(da - db)[both] / da[both]).max() < 1e-6


# -------------------------------------------------------------------------------- bad input

def _run_main(args):
    from realy_build.rendering.cli import main

    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        code = main(args)
    return code, err.getvalue().strip()


def _bad_copy(james_dir: Path, tmp: Path, *, texture: bytes | None = None, mtl: str | None = None) -> Path:
    for name in ("james.obj", "james.obj.mtl", "james.jpg"):
        shutil.copy(james_dir / name, tmp / name)
    if texture is not None:
        (tmp / "james.jpg").write_bytes(texture)
    if mtl is not None:
        (tmp / "james.obj.mtl").write_text(mtl)
    return tmp / "james.obj"


@pytest.mark.parametrize("case", ["missing mesh", "missing texture", "unreadable image", "empty mesh",
                                  "non-finite vertices", "negative focal length", "angle limit", "unknown preset"])
def test_bad_input_one_line_and_no_partial_output(bpy_mod, james_dir, james, tmp_path, case):
    out = tmp_path / "out" / "james"
    src = tmp_path / "src"
    src.mkdir()
    args = ["--config", "realy", "--out", str(out), "--quiet"] + sum((["--set", o] for o in FAST + SMALL), [])
    needle = None
    if case == "missing mesh":
        mesh, needle = src / "nope.obj", "subject nope: " + str(src / "nope.obj") + ": mesh not found"
    elif case == "missing texture":
        mesh = _bad_copy(james_dir, src)
        (src / "james.jpg").unlink()
        needle = "james.jpg: texture"
    elif case == "unreadable image":
        mesh, needle = _bad_copy(james_dir, src, texture=b"not a jpeg at all"), "james.jpg: cannot read the texture"
    elif case == "empty mesh":
        mesh = src / "empty.obj"
        mesh.write_text("# nothing\n")
        needle = "empty.obj"
    elif case == "non-finite vertices":
        bad = james.copy()
        bad.vertices[10, 1] = np.nan
        mesh = src / "nan.obj"
        write_obj(mesh, bad)
        needle = "nan.obj"
    else:
        mesh = _bad_copy(james_dir, src)
        key = {"negative focal length": ("camera.fx=-10.0", "'camera.fx'"),
               "angle limit": ("views.max_angle_deg=120.0", "'views.max_angle_deg'"),
               "unknown preset": ('lights.presets=["disco"]', "'disco'")}[case]
        args += ["--set", key[0]]
        needle = key[1]
    code, err = _run_main(["--mesh", str(mesh), *args])
    assert code == 2
    lines = [ln for ln in err.splitlines() if ln.startswith("realy-render: error:")]
    assert len(lines) == 1 and needle in lines[0], err
    assert not out.exists()
    assert not (out.parent.exists() and any(out.parent.iterdir()))


@pytest.mark.slow
def test_vertex_colours_and_plain_meshes(bpy_mod, james_dir, james, tmp_path):
    """A PLY with vertex colours is rendered with them; a mesh with neither texture nor colours
    gets the plain skin material and a warning."""
    from realy_build.core.ply import write_ply
    from realy_build.rendering.views import render_subject

    cfg = load_config("realy", FAST + SMALL + ["views.random=0", "output.crop_size=0"])
    colours = np.where((james.vertices[:, 0] > np.median(james.vertices[:, 0]))[:, None],
                       [[230, 25, 25]], [[25, 25, 230]]).astype(np.uint8)
    write_ply(tmp_path / "half.ply", james, vertex_colors_u8=colours)
    plain = james.copy()
    plain.uv = plain.face_uv = plain.mtllib = None
    write_obj(tmp_path / "plain.obj", plain)
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        render_subject(tmp_path / "half.ply", tmp_path / "half", cfg, 0, quiet=True)
        render_subject(tmp_path / "plain.obj", tmp_path / "plain", cfg, 0, quiet=True)
    assert "plain.obj" not in err.getvalue() and "subject plain: no texture or vertex colours" in err.getvalue()
    assert "subject half:" not in err.getvalue()
    rgb = png.read_png(tmp_path / "half" / "view_00_rgb.png").astype(float)
    mask = png.read_png(tmp_path / "half" / "view_00_mask.png") > 0
    red, blue = rgb[..., 0] > 2 * rgb[..., 2], rgb[..., 2] > 2 * rgb[..., 0]
    assert (red & mask).sum() > 0.3 * mask.sum() and (blue & mask).sum() > 0.3 * mask.sum()
    skin = png.read_png(tmp_path / "plain" / "view_00_rgb.png").astype(float)[mask]
    r, g, b = skin.mean(axis=0)
    assert r > 1.05 * g > 1.05 * b and (skin[:, 0] >= skin[:, 2]).mean() > 0.99  # skin-like, uniform
