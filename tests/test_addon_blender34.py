"""The add-on's own tests (``blender_addon/tests``) inside a real Blender binary (Debian's 3.4.1).

The same test files run in-process under the bpy 5.0 wheel (they are collected with the rest of
the suite); here ``blender -b --factory-startup --python-expr`` runs pytest on them inside
Blender's own Python once (a module fixture), so the add-on is also checked on its oldest
supported Blender. The venv's site-packages is appended (not prepended) to Blender's path to find
pytest while Blender keeps Debian's numpy (``../shared/NOTES.md``). Skips without a ``blender``
binary on PATH (``scripts/setup.sh`` installs Debian's). ``REALY_REQUIRE_DATA`` passes through:
with it set, the inner tests fail instead of skipping on missing reference data.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sysconfig
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
ADDON_TESTS = ROOT / "blender_addon" / "tests"
TIMEOUT_S = 1200
pytestmark = pytest.mark.slow


def blender_pytest_command(blender: str, paths: list[Path]) -> list[str]:
    site = sysconfig.get_paths()["purelib"]  # this interpreter's (the venv's) site-packages: pytest
    expr = "; ".join([
        "import sys",
        f"sys.path.append({site!r})",
        "import bpy, pytest",
        "print('REALY_BLENDER_VERSION', bpy.app.version_string, flush=True)",
        f"sys.exit(int(pytest.main(['-q', '-p', 'no:cacheprovider', '-p', 'no:xdist', '-p', 'no:randomly', "
        f"'--rootdir', {str(ROOT)!r}, *{[str(p) for p in paths]!r}])))",
    ])
    return [blender, "-b", "--factory-startup", "--python-exit-code", "1", "--python-expr", expr]


@pytest.fixture(scope="module")
def blender_run():
    blender = shutil.which("blender")
    if blender is None:
        pytest.skip("no `blender` binary on PATH (scripts/setup.sh installs Debian's)")
    env = dict(os.environ)  # REALY_REQUIRE_DATA among it
    t0 = time.monotonic()
    run = subprocess.run(blender_pytest_command(blender, [ADDON_TESTS]), cwd=ROOT, env=env, capture_output=True,
                         text=True, timeout=TIMEOUT_S)
    run.seconds = time.monotonic() - t0
    return run


def _summary(out: str) -> dict[str, int]:
    """Counts of pytest's last summary line ("3 failed, 40 passed, 2 skipped in 12.3s")."""
    lines = [ln for ln in out.splitlines() if re.search(r"\b(passed|failed|error|errors|skipped)\b.* in [\d.]+s", ln)]
    if not lines:
        return {}
    return {kind.rstrip("s") if kind == "errors" else kind: int(n)
            for n, kind in re.findall(r"(\d+) (passed|failed|errors?|skipped|xfailed|xpassed|deselected)", lines[-1])}


def test_addon_tests_pass_inside_blender_34(blender_run):
    out = blender_run.stdout + blender_run.stderr
    tail = "\n".join(out.splitlines()[-60:])
    version = re.search(r"REALY_BLENDER_VERSION (\S+)", out)
    assert version is not None, f"Blender did not run the expression:\n{tail}"
    counts = _summary(blender_run.stdout)
    print(f"Blender {version.group(1)}: {counts} in {blender_run.seconds:.1f} s")
    assert blender_run.returncode == 0, f"rc {blender_run.returncode}, {counts}:\n{tail}"
    assert counts.get("passed", 0) > 0 and not counts.get("failed") and not counts.get("error"), tail
    assert tuple(int(x) for x in version.group(1).split(".")[:2]) >= (3, 4)


def test_summary_parser():
    assert _summary("x\n2 failed, 40 passed, 3 skipped in 12.30s\n") == {"failed": 2, "passed": 40, "skipped": 3}
    assert _summary("1 passed, 1 error in 0.5s") == {"passed": 1, "error": 1}
    assert _summary("no summary") == {}
