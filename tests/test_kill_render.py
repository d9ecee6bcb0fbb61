"""Signals during a real render (``python -m realy_build.render`` with the bpy wheel, and Debian's
``blender -b -P realy_build/render.py`` when installed).

* While Cycles renders, the main thread is in C and Python's signal handlers wait for the render
  to return (minutes at high sample counts: before issue 13 a SIGTERM during a 2048-sample view
  was still not handled 10 minutes later). The command must still stop at once: exit 143 for
  SIGTERM, 130 for Ctrl-C, with its staging folder removed and no process left.
* SIGKILL cannot be handled: the staging folder ``.NAME.partial-PID`` stays behind, and the next
  run removes it (its process is dead).
* A rerun after a kill writes the same output as an uninterrupted run: Cycles on the CPU with a
  fixed seed (no denoising, no adaptive sampling) gives byte-identical images, so every file is
  compared byte for byte, views.json without its timings.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
ANCHOR = Path(__file__).resolve().parents[2] / "shared" / "anchors" / "menpo3d_data"
#: Small but real: two views and their crops, each view ~0.3 s on 2 cores.
SHORT = ["image.width=128", "image.height=128", "camera.fx=312.5", "camera.fy=312.5", "camera.cx=64.0",
         "camera.cy=64.0", "cycles.samples=64", "cycles.adaptive_sampling=false", "cycles.denoise=false",
         "views.random=1", "output.crop_size=64"]
#: One view that takes minutes: a signal always arrives during the render.
ENDLESS = [*SHORT[:6], "cycles.samples=1000000", "cycles.adaptive_sampling=false", "cycles.denoise=false",
           "views.random=0", "output.crop_size=0"]
EXIT_WITHIN_S = 5.0


def _sets(overrides: list[str]) -> list[str]:
    return sum((["--set", o] for o in overrides), [])


def _command(kind: str, mesh: Path, out: Path, overrides: list[str]) -> list[str]:
    args = ["--mesh", str(mesh), "--out", str(out), "--quiet", *_sets(overrides)]
    if kind == "wheel":
        return [sys.executable, "-m", "realy_build.render", *args]
    return ["/usr/bin/blender", "-b", "--factory-startup", "-P", str(ROOT / "realy_build" / "render.py"), "--", *args]


@pytest.fixture(scope="module")
def scan(tmp_path_factory) -> Path:
    if not (ANCHOR / "james.obj").is_file():
        pytest.skip(f"menpo3d sample data not found in the shared anchors ({ANCHOR})")
    pytest.importorskip("bpy")
    src = tmp_path_factory.mktemp("scan")
    for name in ("james.obj", "james.obj.mtl", "james.jpg"):
        shutil.copy(ANCHOR / name, src / name)
    return src / "james.obj"


def _staging(out: Path) -> list[Path]:
    return sorted(out.parent.glob(f".{out.name}.*")) if out.parent.is_dir() else []


def _alive_with(text: str) -> list[int]:
    """Processes whose command line mentions ``text`` (the test's unique output path)."""
    pids = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                cmd = Path(f"/proc/{entry}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            except OSError:
                continue
            if text in cmd:
                pids.append(int(entry))
    return pids


def _start(cmd: list[str]) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.Popen(cmd, cwd=str(ROOT), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env)


def _wait_for(pred, proc: subprocess.Popen, timeout: float = 90.0) -> None:
    t0 = time.monotonic()
    while not pred():
        if proc.poll() is not None:
            raise AssertionError(f"the render ended before the signal (code {proc.returncode}): {proc.stderr.read()}")
        if time.monotonic() - t0 > timeout:
            proc.kill()
            raise AssertionError("the render did not get going")
        time.sleep(0.02)


def _snapshot(out: Path) -> dict[str, bytes]:
    """Every file of an output folder; views.json without its timings (the only thing that differs)."""
    files = {}
    for p in sorted(out.rglob("*")):
        if p.is_file():
            data = p.read_bytes()
            if p.name == "views.json":
                doc = json.loads(data)
                doc.pop("seconds", None)
                for v in doc.get("views", []):
                    v.pop("seconds", None)
                data = json.dumps(doc, sort_keys=True).encode()
            files[str(p.relative_to(out))] = data
    return files


@pytest.fixture(scope="module")
def uninterrupted(scan, tmp_path_factory) -> dict[str, bytes]:
    out = tmp_path_factory.mktemp("uninterrupted") / "james"
    run = subprocess.run(_command("wheel", scan, out, SHORT), cwd=str(ROOT), capture_output=True, text=True,
                         timeout=300, env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert run.returncode == 0, run.stderr[-2000:]
    files = _snapshot(out)
    assert "view_01_rgb.png" in files and "crop64/view_01_depth.exr" in files and ".realy-output" in files
    return files


@pytest.mark.parametrize("kind, sig, code", [("wheel", signal.SIGTERM, 143), ("wheel", signal.SIGINT, 130),
                                             ("blender", signal.SIGTERM, 143)])
def test_signal_during_a_cycles_render_stops_at_once(scan, tmp_path, kind, sig, code):
    if kind == "blender" and not Path("/usr/bin/blender").is_file():
        pytest.skip("no /usr/bin/blender (Debian's Blender 3.4: scripts/setup.sh installs it)")
    out = tmp_path / "renders" / "james"
    proc = _start(_command(kind, scan, out, ENDLESS))
    _wait_for(lambda: bool(_staging(out)), proc)  # the staging folder: the scene is built, Cycles starts
    time.sleep(1.0)
    t0 = time.monotonic()
    proc.send_signal(sig)
    try:
        err = proc.communicate(timeout=60)[1]
    finally:
        proc.kill()
    seconds = time.monotonic() - t0
    assert proc.returncode == code, err[-2000:]
    assert seconds < EXIT_WITHIN_S, f"exit {seconds:.1f} s after the signal"
    assert err.strip().splitlines()[-1] == (f"realy-render: stopped by signal {int(sig)} during a render; "
                                            "nothing half-written was kept")
    assert "Traceback" not in err
    assert _staging(out) == [] and not out.exists()
    assert _alive_with(str(out)) == []
    print(f"\n{kind}: signal {int(sig)} during a 1,000,000-sample view: exit {proc.returncode} after {seconds:.2f} s")


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM])
def test_rerun_after_a_kill_equals_an_uninterrupted_run(scan, tmp_path, uninterrupted, sig):
    out = tmp_path / "renders" / "james"
    (tmp_path / "renders").mkdir()
    (tmp_path / "renders" / "neighbour.txt").write_text("keep")
    cmd = _command("wheel", scan, out, SHORT)
    proc = _start(cmd)
    _wait_for(lambda: any((s / "view_00_rgb.png").exists() for s in _staging(out)), proc)  # mid-run: a view done
    proc.send_signal(sig)
    err = proc.communicate(timeout=60)[1]
    assert proc.returncode == (-9 if sig == signal.SIGKILL else 143), err[-2000:]
    assert _alive_with(str(out)) == [] and not out.exists()
    left = _staging(out)
    if sig == signal.SIGKILL:  # nothing could clean up: the staging folder of the dead process is there
        assert [p.name for p in left] == [f".james.partial-{proc.pid}"]
    else:
        assert left == [] and "stopped by signal 15" in err

    rerun = subprocess.run(cmd, cwd=str(ROOT), capture_output=True, text=True, timeout=300,
                           env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert rerun.returncode == 0, rerun.stderr[-2000:]
    assert _staging(out) == []  # the dead process's staging folder went with the rerun
    assert sorted(p.name for p in (tmp_path / "renders").iterdir()) == ["james", "neighbour.txt"]
    again = _snapshot(out)
    assert again.keys() == uninterrupted.keys()
    differ = [name for name in again if again[name] != uninterrupted[name]]
    assert differ == [], f"the rerun differs from an uninterrupted run in {differ}"
