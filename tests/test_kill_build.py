"""Stop signals during `realy-build synth`, as real processes (``python -m realy_build.cli``).

SIGTERM: the command exits with 143 and one line, keeps nothing half-written (a new benchmark
folder does not appear, an earlier benchmark stays byte-identical). SIGKILL cannot be handled:
its staging folder stays behind, and the next run removes it and writes exactly what an
uninterrupted run writes. The menpo3d template comes from ../shared/anchors (no download).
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

import pytest

ANCHORS = Path(__file__).resolve().parents[2] / "shared" / "anchors"
MENPO = ANCHORS / "menpo3d_data"
ROOT = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.skipif(not (MENPO / "template.ply").is_file(), reason=f"reference data not found at {MENPO}")


def tree(root: Path) -> dict[str, str]:
    """Every entry under ``root``, hidden ones too: sha256 of files, 'dir' for folders. In
    synth.json the predictions folder is left out: it is the path as given on the command line."""
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for name in dirnames:
            out[str((Path(dirpath) / name).relative_to(root))] = "dir"
        for name in filenames:
            p = Path(dirpath) / name
            data = p.read_bytes()
            if p == root / "synth.json":
                meta = json.loads(data)
                meta["predictions"].pop("folder")
                data = json.dumps(meta).encode()
            out[str(p.relative_to(root))] = hashlib.sha256(data).hexdigest()
    return out


def synth(out: Path, seed: int, cache: Path, masks: Path | None = None) -> subprocess.Popen:
    """``realy-build synth`` of two subjects (``masks``: the template masks an earlier run wrote,
    which saves making them again)."""
    env = {**os.environ, "REALY_MENPO3D_DATA": str(MENPO), "REALY_CACHE": str(cache), "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-m", "realy_build.cli", "synth", "--template", "menpo3d", "--out", str(out), "-n", "2",
           "--density", "1", "--seed", str(seed), "--predictions", str(out / "predictions"), "--quiet"]
    cmd += ["--masks", str(masks)] if masks is not None else []
    return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def finish(proc: subprocess.Popen) -> tuple[int, str]:
    _, err = proc.communicate(timeout=120)
    return proc.returncode, err


def kill_mid_run(proc: subprocess.Popen, out: Path, sig: int) -> tuple[int, str]:
    """Send ``sig`` once the first subject is complete in the staging folder (the second is still to come)."""
    deadline = time.monotonic() + 60
    stage = out / f".synth.partial-{proc.pid}"
    while not (stage / "ground_truth" / "1" / "regions.npz").is_file():
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "the run never reached its first subject"
        time.sleep(0.02)
    assert not (stage / "synth.json").exists()  # really mid-run
    proc.send_signal(sig)
    return finish(proc)


def test_sigterm_and_sigkill_during_synth(tmp_path):
    cache = tmp_path / "cache"
    ref = tmp_path / "ref"
    code, err = finish(synth(ref, 1, cache))  # the uninterrupted run
    assert code == 0, err
    reference = tree(ref)
    assert "synth.json" in reference and "predictions/2.obj" in reference
    masks = shutil.copytree(ref / "template_masks", tmp_path / "masks")

    # SIGTERM into a new folder (and a new parent): neither appears
    fresh = tmp_path / "new" / "bench"
    code, err = kill_mid_run(synth(fresh, 1, cache, masks), fresh, signal.SIGTERM)
    assert code == 143, err
    assert [ln for ln in err.splitlines() if ln.startswith("realy-build synth")] == \
        ["realy-build synth: stopped by signal 15; nothing half-written was kept"]
    assert not (tmp_path / "new").exists()

    # SIGKILL: its staging folder stays; the next run removes it and equals the uninterrupted run
    bench = tmp_path / "bench"
    proc = synth(bench, 1, cache, masks)
    code, err = kill_mid_run(proc, bench, signal.SIGKILL)
    assert code == -signal.SIGKILL
    assert [p.name for p in bench.iterdir()] == [f".synth.partial-{proc.pid}"]
    code, err = finish(synth(bench, 1, cache, masks))
    assert code == 0, err
    assert tree(bench) == reference

    # SIGTERM while another seed replaces that benchmark: it stays as it was, byte for byte
    code, err = kill_mid_run(synth(bench, 2, cache, masks), bench, signal.SIGTERM)
    assert code == 143, err
    assert tree(bench) == reference
    assert not list(tmp_path.glob("**/.*partial-*")) and not list(tmp_path.glob("**/.*.old-*"))
