"""Stopping ``realy-eval`` and ``realy-eval basis`` with SIGTERM or SIGKILL in the middle of their work.

* SIGTERM: exit code 143, one line on stderr, no staging folder, no report of the stopped run (an
  earlier run's results in --save are left byte-identical), and no worker process left.
* SIGKILL: no worker process outlives the command (they die with their parent); the staging folder
  it leaves is removed by the next run, whose results equal those of an uninterrupted run.

Each command runs as a real process (``python -m realy_eval.cli``); its pool workers are found as
its children in /proc, and must be gone (or zombies) within 3 s of the kill.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from realy_eval.protocol import REGIONS

#: how long a stopped command's workers may take to end
WORKERS_GONE_S = 3.0
#: the longest any poll below waits for a command to reach the point where it is killed
REACH_S = 120.0


def _cmdline(pid: int) -> bytes | None:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as fh:
            return fh.read()
    except OSError:
        return None


def children(pid: int) -> list[int]:
    """The live (non-zombie) pool workers of ``pid`` from /proc: its children that are forks of it
    (the same command line; a ``git`` run at import time, say, is not one)."""
    kids = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as fh:
                fields = fh.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid and fields[0] != "Z" and _cmdline(int(entry)) == _cmdline(pid):
            kids.append(int(entry))
    return kids


def alive(pids: list[int]) -> list[int]:
    """Which of ``pids`` still run (zombies, which only wait to be reaped, do not)."""
    out = []
    for pid in pids:
        try:
            with open(f"/proc/{pid}/stat") as fh:
                state = fh.read().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if state != "Z":
            out.append(pid)
    return out


def wait_until(condition, what: str, proc: subprocess.Popen, timeout: float = REACH_S):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        value = condition()
        if value:
            return value
        if proc.poll() is not None:
            pytest.fail(f"the command ended (exit code {proc.returncode}) before {what}: {proc.stderr.read()}")
        time.sleep(0.02)
    proc.kill()
    pytest.fail(f"timed out waiting for {what}")


def staging(folder: Path) -> list[str]:
    return sorted(n for n in os.listdir(folder) if ".partial-" in n or ".part-" in n) if folder.is_dir() else []


def files_state(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def stop(proc: subprocess.Popen, sig: int, workers: list[int]) -> tuple[int, str]:
    """Send ``sig``; return the exit code and stderr once it has ended, after checking that no
    worker survives it by more than :data:`WORKERS_GONE_S`."""
    try:
        with open(f"/proc/{proc.pid}/status") as fh:
            masks = " ".join(ln.replace("\t", " ") for ln in fh.read().splitlines() if ln.startswith("Sig"))
    except OSError:
        masks = "?"
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    proc.masks = masks  # for the failure messages: were the signals caught, blocked?
    t0 = time.monotonic()
    while alive(workers) and time.monotonic() - t0 < WORKERS_GONE_S:
        time.sleep(0.05)
    survivors = alive(workers)
    for pid in survivors:  # do not leave them running whatever the outcome
        os.kill(pid, signal.SIGKILL)
    assert survivors == [], f"workers {survivors} outlived the command by {WORKERS_GONE_S} s"
    return proc.returncode, err


# ------------------------------------------------------------------------------------- realy-eval


#: the predictions the kill tests evaluate: two, so that with 2 workers both are busy when killed
SUBJECTS = ("1", "2")


@pytest.fixture(scope="module")
def predictions(synth_bench, tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("kill_predictions")
    for sid in SUBJECTS:
        shutil.copyfile(synth_bench.predictions / f"{sid}.obj", folder / f"{sid}.obj")
    return folder


def eval_command(bench, predictions: Path, save: Path, workers: int) -> list[str]:
    return [sys.executable, "-m", "realy_eval.cli", *bench.args(predictions), "--save", str(save),
            "--workers", str(workers), "--no_plots", "--quiet"]


def start(cmd: list[str]) -> subprocess.Popen:
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def started_evaluating(proc: subprocess.Popen, save: Path, workers: int):
    """Wait until the command evaluates (its staging folder exists, and with a pool, the workers
    run); then a little longer, so that it is killed in the middle of a subject. Returns the workers."""
    wait_until(lambda: staging(save), "the staging folder", proc)
    kids = wait_until(lambda: children(proc.pid) if len(children(proc.pid)) >= workers else [], "the workers",
                      proc) if workers > 1 else []
    time.sleep(0.7)
    return kids


@pytest.fixture(scope="module")
def uninterrupted(synth_bench, predictions, tmp_path_factory) -> Path:
    save = tmp_path_factory.mktemp("kill_reference") / "out"
    res = subprocess.run(eval_command(synth_bench, predictions, save, 2), capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr
    return save


@pytest.mark.parametrize("workers", [1, 2])
def test_sigterm_leaves_nothing(synth_bench, predictions, uninterrupted, tmp_path, workers):
    """1 worker, into a new folder: no folder is left. 2 workers, into the folder of an earlier run:
    its results are left byte-identical."""
    save = tmp_path / "out"
    if workers == 2:
        shutil.copytree(uninterrupted, save)
    before = files_state(save) if save.exists() else None
    proc = start(eval_command(synth_bench, predictions, save, workers))
    kids = started_evaluating(proc, save, workers)
    code, err = stop(proc, signal.SIGTERM, kids)
    assert code == 143, (err, proc.masks)
    assert err.strip().splitlines() == ["realy-eval: stopped by signal 15; nothing half-written was kept"], err
    if before is None:
        assert not os.path.lexists(save)
    else:
        assert staging(save) == []
        assert files_state(save) == before  # the earlier results, untouched


def test_sigkill_then_rerun_equals_an_uninterrupted_run(synth_bench, predictions, uninterrupted, tmp_path):
    """SIGKILL with 1, then with 2 workers (the second run removes the first one's staging), then a
    rerun: no worker survives a kill, no staging survives the next run, the results are the same."""
    save = tmp_path / "out"
    stale = []
    for workers in (1, 2):
        proc = start(eval_command(synth_bench, predictions, save, workers))
        kids = started_evaluating(proc, save, workers)
        assert stale == [] or not set(stale) & set(staging(save))  # the dead run's staging is gone
        code, _ = stop(proc, signal.SIGKILL, kids)
        assert code == -signal.SIGKILL
        stale = staging(save)
        assert stale == [f".realy-eval.partial-{proc.pid}"]
    res = subprocess.run(eval_command(synth_bench, predictions, save, 2), capture_output=True, text=True,
                         timeout=600)
    assert res.returncode == 0, res.stderr
    assert staging(save) == [] and not [p for p in save.rglob(".*")]
    assert (save / "REALY_error.txt").read_bytes() == (uninterrupted / "REALY_error.txt").read_bytes()
    a, b = (json.loads((s / "results.json").read_text()) for s in (save, uninterrupted))
    for x, y in zip(a["subjects"], b["subjects"], strict=True):
        assert x["subject"] == y["subject"] and x["status"] == y["status"] == "ok"
        assert x["errors_mm"] == y["errors_mm"] and x["regions"] == y["regions"]
    assert sorted(p.relative_to(save / "error_maps").as_posix() for p in (save / "error_maps").rglob("*.ply")) == \
        sorted(f"{s}/{r}.ply" for s in SUBJECTS for r in REGIONS)


# ------------------------------------------------------------------------------------------ basis


@pytest.fixture(scope="module")
def many_meshes(tmp_path_factory) -> Path:
    """24 meshes of 2,500 vertices: the readers run in a pool (16 or more meshes), and the export
    takes long enough to be stopped while its staging folder exists."""
    from realy_build.core.mesh import Mesh
    from realy_build.core.obj import write_obj

    folder = tmp_path_factory.mktemp("kill_basis") / "meshes"
    folder.mkdir()
    nx = ny = 50
    x, y = np.meshgrid(np.linspace(-1, 1, nx), np.linspace(-1, 1, ny))
    v = np.stack([x.ravel() * 60, y.ravel() * 70, 30 * np.cos(x.ravel()) * np.cos(y.ravel())], axis=1)
    idx = np.arange(nx * ny).reshape(ny, nx)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    rng = np.random.default_rng(0)
    for i in range(24):
        bump = np.sin(v / 40.0 @ rng.normal(size=(3, 3))) * rng.normal(size=3) * 3
        write_obj(folder / f"mesh_{i:03d}.obj", Mesh(v + bump, faces))
    return folder


def basis_command(meshes: Path, out: Path) -> list[str]:
    return [sys.executable, "-m", "realy_eval.cli", "basis", "--meshes", str(meshes), "--out", str(out),
            "--samples", "20", "--show", "1", "--plot", "projection", "--quiet"]


def test_basis_sigterm_while_reading_stops_the_readers(many_meshes, tmp_path):
    out = tmp_path / "model.npz"
    proc = start(basis_command(many_meshes, out))
    kids = wait_until(lambda: children(proc.pid), "the mesh readers", proc)
    code, err = stop(proc, signal.SIGTERM, kids)
    assert code == 143, err
    assert "stopped by signal 15" in err and "Traceback" not in err
    assert sorted(os.listdir(tmp_path)) == []


def test_basis_sigterm_and_sigkill_during_the_export(many_meshes, tmp_path):
    out = tmp_path / "model.npz"
    proc = start(basis_command(many_meshes, out))
    wait_until(lambda: staging(tmp_path), "the staging folder .model.partial-PID", proc)
    code, err = stop(proc, signal.SIGTERM, [])
    assert code == 143, err
    assert os.listdir(tmp_path) == []  # the staging folder is gone, nothing was moved into place

    proc = start(basis_command(many_meshes, out))
    wait_until(lambda: staging(tmp_path), "the staging folder .model.partial-PID", proc)
    code, _ = stop(proc, signal.SIGKILL, [])
    assert code == -signal.SIGKILL
    assert staging(tmp_path) == [f".model.partial-{proc.pid}"] and not out.exists()

    res = subprocess.run(basis_command(many_meshes, out), capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr
    assert staging(tmp_path) == []  # the killed run's staging was removed by this one
    assert np.load(out)["mean"].shape == (50 * 50, 3)
    assert sorted(os.listdir(tmp_path)) == ["model.mat", "model.npz", "model_measures.png", "model_meshes",
                                            "model_report.json", "model_variations.png"]
