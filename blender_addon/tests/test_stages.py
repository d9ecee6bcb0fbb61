"""The suite's stages run from Blender (``realy.run_stage``): real subprocesses of the suite's
environment (here ``ROOT/.venv``), run to completion in background mode, their results loaded into
the scene; a failing stage is its command's own one-line error with nothing in the scene changed.

One real ``realy-build synth`` (the smallest: density 1, two subjects; ~4 s) is run through the
operator once per module; the other stages are checked against fake commands (shell scripts in a
fake environment that record their arguments), since a real wrap, align, render or evaluation takes
from 20 s to minutes and each has its own tests in ``tests/``.
"""

from __future__ import annotations

import os
import stat

import bpy
import numpy as np
import pytest
from addon_helpers import ADDON, ROOT, anchor, scene_state
from realy_blender import meshdata, stage_ops
from realy_blender.realy_build.core.errors import InputError
from realy_blender.realy_build.core.keypoints import read_points
from realy_blender.realy_build.core.mesh import read_mesh

ENV = ROOT / ".venv"
REGIONS = ("nose", "mouth", "forehead", "cheek")


def _prefs():
    return bpy.context.preferences.addons[ADDON].preferences


@pytest.fixture
def environment(monkeypatch):
    """The preference pointing at the suite's environment (the one running these tests' suite)."""
    if not (ENV / "bin" / "realy-build").is_file():
        pytest.fail(f"the suite's environment {ENV} has no bin/realy-build (run scripts/setup.sh)")
    monkeypatch.delenv("REALY_SUITE_ENV", raising=False)
    old = _prefs().environment
    _prefs().environment = str(ENV)
    yield ENV
    _prefs().environment = old


@pytest.fixture
def no_environment(monkeypatch):
    monkeypatch.delenv("REALY_SUITE_ENV", raising=False)
    old = _prefs().environment
    _prefs().environment = ""
    yield
    _prefs().environment = old


FAKE = """#!/bin/sh
# a fake suite command: records its arguments (and the landmark files it was given), then
# does what $FAKE_ACTION says
printf '%s\\n' "$@" > "{record}.$(basename "$0")"
for a in "$@"; do case "$a" in *realy-stage-*) cat "$a" > "{record}.given";; esac; done
case "$FAKE_ACTION" in
  fail) printf 'fake 1/4 [\\rfake 3/4 [\\n' >&2
        name=$(basename "$0"); [ "$name" = realy-build ] && name="$name $1"
        echo "$name: warning: not this one" >&2
        echo "$name: error: the fake refuses: $2" >&2; exit 2;;
  wrap) out=""; prev=""; for a in "$@"; do [ "$prev" = "--out" ] && out="$a"; prev="$a"; done
        mkdir -p "$out" && cp "$FAKE_RETOPO" "$out/retopo.obj"
        echo "realy-build wrap: warning: a fake warning" >&2; exit 3;;
esac
exit 0
"""


@pytest.fixture
def fake_env(tmp_path, monkeypatch):
    """An environment whose realy-build, realy-render and realy-eval are :data:`FAKE`."""
    env = tmp_path / "fake-env"
    (env / "bin").mkdir(parents=True)
    record = tmp_path / "argv"
    for name in ("realy-build", "realy-render", "realy-eval"):
        path = env / "bin" / name
        path.write_text(FAKE.format(record=record))
        path.chmod(path.stat().st_mode | stat.S_IXUSR)
    monkeypatch.delenv("REALY_SUITE_ENV", raising=False)
    monkeypatch.setenv("FAKE_ACTION", "fail")
    old = _prefs().environment
    _prefs().environment = str(env)

    def argv(name: str) -> list[str]:
        return (tmp_path / f"argv.{name}").read_text().splitlines()
    argv.given = tmp_path / "argv.given"
    yield argv
    _prefs().environment = old


def _after(argv: list[str], flag: str) -> str:
    assert flag in argv, (flag, argv)
    return argv[argv.index(flag) + 1]


def _meshes_of(coll) -> dict:
    out = {}
    for obj in coll.objects:
        V = meshdata.vertices_of(obj)
        out[obj.name] = (obj["realy_source"], V, len(obj.data.polygons))
    return out


@pytest.fixture(scope="module")
def bench(tmp_path_factory, addon):
    """A real ``realy-build synth`` run through the operator: the benchmark and what it loaded."""
    data = anchor("realy_data", "HIFI3D.obj").parent
    if not (ENV / "bin" / "realy-build").is_file():
        pytest.fail(f"the suite's environment {ENV} has no bin/realy-build (run scripts/setup.sh)")
    bpy.ops.wm.read_homefile(use_empty=True)
    old, _prefs().environment = _prefs().environment, str(ENV)
    out = tmp_path_factory.mktemp("stages") / "bench"
    try:
        result = bpy.ops.realy.run_stage(stage="SYNTH", out=str(out), subjects=2, seed=5, density=1,
                                         predictions=True, realy_data=str(data))
    finally:
        _prefs().environment = old
    state = bpy.context.scene.realy
    loaded = {"result": result, "collections": sorted(c.name for c in bpy.data.collections),
              "meshes": _meshes_of(bpy.data.collections["REALY 1"]),
              "state": (state.stage_running, state.stage_progress, state.stage_status, state.last_error)}
    return out, data, loaded


# ------------------------------------------------------------------------------------ real runs

@pytest.mark.slow
def test_synth_runs_to_completion_and_its_first_subject_is_loaded(bench):
    out, _, loaded = bench
    assert loaded["result"] == {"FINISHED"}
    assert sorted(p.name for p in (out / "REALY_HIFI3D_keypoints").iterdir()) == ["1.obj", "2.obj"]
    assert (out / ".realy-output").read_text().strip() == "realy-build synth"
    assert sorted((out / "predictions").glob("*.obj")) == [out / "predictions" / "1.obj", out / "predictions" / "2.obj"]
    assert loaded["collections"] == ["REALY 1"]  # the first subject only
    meshes = loaded["meshes"]
    assert sorted(meshes) == sorted(["1 keypoints", "1 retopo", "1 scan", "1 scan_raw", *(f"1 {r}" for r in REGIONS)])
    for name, (source, V, n_polygons) in meshes.items():
        assert source.startswith(str(out)), source
        if name == "1 keypoints":
            pts = read_points(source)
            assert pts.shape == (85, 3) and n_polygons == 0
            assert np.array_equal(V, pts.astype(np.float32).astype(np.float64))
            continue
        mesh = read_mesh(source)
        assert len(V) == mesh.n_vertices and n_polygons == mesh.n_faces, name
        assert np.array_equal(V, mesh.vertices.astype(np.float32).astype(np.float64)), name
    assert len(meshes["1 retopo"][1]) == 20481 and meshes["1 retopo"][2] == 40832  # HIFI3D's topology
    assert all(len(meshes[f"1 {r}"][1]) > 500 for r in REGIONS)
    running, progress, status, error = loaded["state"]
    assert not running and progress == 1.0 and status.startswith("synth: done in ") and error == ""


@pytest.mark.parametrize("case", ["out is a file", "too many subjects"])
def test_a_failing_stage_is_its_one_line_error_and_nothing_changes(environment, tmp_path, case):
    anchor("realy_data", "HIFI3D.obj")
    bpy.ops.realy.import_mesh(filepath=str(anchor("realy_data", "HIFI3D.obj")))
    before = scene_state()
    out = tmp_path / "bench"
    kwargs = {"subjects": 1, "density": 1, "realy_data": str(anchor("realy_data"))}
    if case == "out is a file":
        out.write_text("not a folder")
        want = "realy-build synth: error: "
        problem = "--out exists and is a file, not a folder"
    else:
        kwargs["subjects"] = 10 ** 6
        want = "realy-build synth: error: argument -n/--subjects: "
        problem = "must be in [1, 10000], got 1000000"
    with pytest.raises(RuntimeError) as err:
        bpy.ops.realy.run_stage(stage="SYNTH", out=str(out), **kwargs)
    line = bpy.context.scene.realy.last_error
    assert line.startswith(want) and problem in line and "\n" not in line, line
    assert f"REALY: {line}" in str(err.value)
    assert scene_state() == before
    assert not bpy.context.scene.realy.stage_running and stage_ops.running_stage() is None
    assert (out.read_text() == "not a folder") if case == "out is a file" else not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == (["bench"] if case == "out is a file" else [])


def test_without_an_environment_the_preference_is_named_and_nothing_runs(no_environment, tmp_path):
    before = scene_state()
    with pytest.raises(RuntimeError) as err:
        bpy.ops.realy.run_stage(stage="SYNTH", out=str(tmp_path / "bench"), subjects=1)
    text = str(err.value)
    assert "the realy-suite environment is not set" in text and "REALY_SUITE_ENV" in text and "Preferences" in text
    _prefs().environment = str(tmp_path)  # a folder that is no environment
    with pytest.raises(RuntimeError, match=r"has no realy-build \(is realy-suite installed there\?"):
        bpy.ops.realy.run_stage(stage="SYNTH", out=str(tmp_path / "bench"), subjects=1)
    assert scene_state() == before and os.listdir(tmp_path) == []


def test_run_command_returns_stdout_or_raises_the_one_line_error(monkeypatch, tmp_path):
    monkeypatch.setenv("REALY_SUITE_ENV", str(ENV))  # the fallback of an empty preference
    assert _prefs().environment == ""
    assert "template-masks" in stage_ops.run_command(["realy-build", "--help"], timeout=60)
    missing = tmp_path / "missing.obj"
    with pytest.raises(InputError) as err:
        stage_ops.run_command(["realy-build", "template-masks", "--mesh", str(missing), "--keypoints",
                               str(missing), "--out", str(tmp_path / "m")], timeout=60)
    assert err.value.line() == f"realy-build template-masks: error: {missing}: template mesh (--mesh) not found"
    with pytest.raises(InputError, match=r"^python: did not finish within 0.5 s, stopped$"):
        stage_ops.run_command([str(ENV / "bin" / "python"), "-c", "import time; time.sleep(30)"], timeout=0.5)
    assert os.listdir(tmp_path) == []


def test_progress_and_lines_are_read_from_standard_error():
    script = ("import sys, time\n"
              "for k in range(5): sys.stderr.write(f'\\rsynth subjects: {k}/4 [00:00]'); sys.stderr.flush()\n"
              "sys.stderr.write('\\nrealy-build synth: error: ' + 'x' * 3 + ' (r\\u00e9sum\\u00e9)\\n')\n"
              "print('out')\nsys.exit(2)\n")
    proc = stage_ops.Process([str(ENV / "bin" / "python"), "-c", script])
    assert proc.wait(60) == 2
    assert proc.progress == 1.0 and proc.stdout == "out\n"
    assert proc.error_line(2) == "realy-build synth: error: xxx (r\u00e9sum\u00e9)"
    assert list(proc.lines) == ["synth subjects: 4/4 [00:00]", "realy-build synth: error: xxx (r\u00e9sum\u00e9)"]


# ------------------------------------------------------------------- the other stages' arguments

def _import_subject(bench):
    out, _, _ = bench
    assert bpy.ops.realy.import_subject(directory=str(out), subject="1") == {"FINISHED"}
    return out


def _fails_unchanged(stage: str, **kwargs) -> str:
    before = scene_state()
    with pytest.raises(RuntimeError) as err:
        bpy.ops.realy.run_stage(stage=stage, **kwargs)
    assert scene_state() == before
    assert bpy.context.scene.realy.last_error in str(err.value)
    return bpy.context.scene.realy.last_error


def test_wrap_takes_the_scan_its_subjects_keypoints_and_metrical_scale(bench, fake_env, tmp_path):
    out = _import_subject(bench)
    scan = bpy.data.objects["1 scan"]
    bpy.context.view_layer.objects.active = scan
    line = _fails_unchanged("WRAP", out=str(tmp_path / "w"), realy_data=str(bench[1]))
    assert line == "realy-build wrap: error: the fake refuses: --scan"
    argv = fake_env("realy-build")
    assert argv[:3] == ["wrap", "--scan", str(out / "ground_truth" / "1" / "scan.obj")]
    assert _after(argv, "--scan-landmarks") == str(out / "REALY_HIFI3D_keypoints" / "1.obj")
    assert _after(argv, "--subject") == "1" and _after(argv, "--out") == str(tmp_path / "w")
    assert _after(argv, "--template") == "hifi3d" and _after(argv, "--realy-data") == str(bench[1])
    scale = float((out / "metrical_scale.txt").read_text().split()[0])
    assert float(_after(argv, "--mm-per-unit")) == scale

    # keypoints placed on the scan itself win: written as x y z rows to a temporary file, removed after
    xyz = np.arange(85 * 3, dtype=np.float64).reshape(85, 3) / 7
    meshdata.set_keypoints(scan, np.arange(85), np.full((85, 3), 1 / 3), xyz)
    _fails_unchanged("WRAP", out=str(tmp_path / "w"), realy_data=str(bench[1]), mm_per_unit=2.5)
    argv = fake_env("realy-build")
    given = _after(argv, "--scan-landmarks")
    assert "realy-stage-" in given and not os.path.exists(given)
    assert np.array_equal(np.loadtxt(fake_env.given), xyz) and float(_after(argv, "--mm-per-unit")) == 2.5


def test_a_flagged_wrap_is_loaded_with_a_warning_and_masks_then_take_its_scan(bench, fake_env, tmp_path,
                                                                             monkeypatch):
    out = _import_subject(bench)
    monkeypatch.setenv("FAKE_ACTION", "wrap")
    monkeypatch.setenv("FAKE_RETOPO", str(out / "ground_truth" / "1" / "retopo.obj"))
    bpy.context.view_layer.objects.active = bpy.data.objects["1 scan"]
    assert bpy.ops.realy.run_stage(stage="WRAP", out=str(tmp_path / "w")) == {"FINISHED"}
    retopo = bpy.context.view_layer.objects.active
    assert retopo.name.startswith("1 retopo") and retopo != bpy.data.objects["1 retopo"]
    assert retopo["realy_source"] == str(tmp_path / "w" / "retopo.obj") and len(retopo.data.vertices) == 20481
    assert retopo["realy_wrap_scan"] == str(out / "ground_truth" / "1" / "scan.obj")
    assert retopo["realy_subject"] == "1"

    monkeypatch.setenv("FAKE_ACTION", "fail")
    _fails_unchanged("MASKS", out=str(tmp_path / "b"))
    argv = fake_env("realy-build")
    assert argv[:5] == ["masks", "--scan", str(out / "ground_truth" / "1" / "scan.obj"), "--retopo",
                        str(tmp_path / "w" / "retopo.obj")]
    assert _after(argv, "--subject") == "1" and _after(argv, "--out") == str(tmp_path / "b")


def test_render_evaluate_and_align_arguments(bench, fake_env, tmp_path):
    out = _import_subject(bench)
    nose = bpy.data.objects["1 nose"]
    bpy.context.view_layer.objects.active = nose
    line = _fails_unchanged("RENDER", out=str(tmp_path / "r"), seed=4, overrides="cycles.samples=1; views.random=2")
    assert line == f"realy-render: error: the fake refuses: {out / 'REALY_scan_region' / '1' / 'nose.obj'}"
    argv = fake_env("realy-render")
    assert argv[:2] == ["--mesh", str(out / "REALY_scan_region" / "1" / "nose.obj")]
    assert _after(argv, "--config") == "preview" and _after(argv, "--seed") == "4" and _after(argv, "--subject") == "1"
    assert [argv[i + 1] for i, a in enumerate(argv) if a == "--set"] == ["cycles.samples=1", "views.random=2"]

    _fails_unchanged("EVALUATE", out=str(tmp_path / "e"), realy_data=str(bench[1]))
    argv = fake_env("realy-eval")
    assert _after(argv, "--REALY_HIFI3D_keypoints") == str(out / "REALY_HIFI3D_keypoints")
    assert _after(argv, "--REALY_scan_region") == str(out / "REALY_scan_region")
    assert _after(argv, "--scale_path") == str(out / "metrical_scale.txt")
    assert _after(argv, "--prediction") == str(out / "predictions") and _after(argv, "--save") == str(tmp_path / "e")
    assert _after(argv, "--template_topology") == "HIFI3D" and _after(argv, "--template_dir") == str(bench[1])

    bpy.context.view_layer.objects.active = bpy.data.objects["1 scan_raw"]
    _fails_unchanged("ALIGN", out=str(tmp_path / "a"), template="menpo3d", detector="dlib")
    argv = fake_env("realy-build")
    assert argv[:3] == ["align", "--scan", str(out / "ground_truth" / "1" / "scan_raw.obj")]
    assert _after(argv, "--detector") == "dlib" and _after(argv, "--template") == "menpo3d"
    assert "--init-landmarks" not in argv and "--realy-data" not in argv


def test_scene_inputs_that_are_missing_are_one_line_each(bench, fake_env, tmp_path):
    with pytest.raises(RuntimeError, match="cannot wrap a scan: select a mesh object"):
        bpy.ops.realy.run_stage(stage="WRAP", out=str(tmp_path / "w"))
    bpy.ops.realy.import_mesh(filepath=str(bench[0] / "ground_truth" / "1" / "scan.obj"))
    line = _fails_unchanged("WRAP", out=str(tmp_path / "w"))
    assert "the wrap needs the scan's landmarks" in line and "85 of its 85 keypoint slots are empty" in line
    line = _fails_unchanged("MASKS", out=str(tmp_path / "m"))
    assert "select a wrap result" in line
    line = _fails_unchanged("SYNTH", out="")
    assert "choose an output folder" in line
    assert not (tmp_path / "argv.realy-build").exists()  # no command ran


def test_a_file_saved_while_a_stage_ran_opens_with_no_stage_running(tmp_path):
    bpy.context.scene.realy.stage_running = True
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "running.blend"))
    bpy.ops.wm.open_mainfile(filepath=str(tmp_path / "running.blend"))
    assert not bpy.context.scene.realy.stage_running and stage_ops.running_stage() is None
