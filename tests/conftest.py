"""Shared fixtures for the evaluation tests: a small synthetic REALY benchmark and a CLI runner."""

from __future__ import annotations

import atexit
import contextlib
import io
import json
import os
import re
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import pytest

ANCHORS = Path(__file__).resolve().parents[2] / "shared" / "anchors"
REALY_DATA = ANCHORS / "realy_data"

# ---------------------------------------------------------------------------------------- caches
# The tests never read or write the user's cache (~/.cache/realy-suite or their own $REALY_CACHE,
# realy_build.data.ENV_CACHE): every run gets a fresh temporary one, removed at exit (the MediaPipe
# calibration of a template is then made once per run, ~10 s). REALY_TEST_CACHE=DIR keeps one across
# runs instead (DIR is used as it is, and kept).
if os.environ.get("REALY_TEST_CACHE"):
    TEST_CACHE = Path(os.environ["REALY_TEST_CACHE"]).expanduser().resolve()
    TEST_CACHE.mkdir(parents=True, exist_ok=True)
else:
    TEST_CACHE = Path(tempfile.mkdtemp(prefix="realy-test-cache-"))
    atexit.register(shutil.rmtree, TEST_CACHE, ignore_errors=True)
os.environ["REALY_CACHE"] = str(TEST_CACHE)  # set, not setdefault: a user's REALY_CACHE is not used either

# ------------------------------------------------------------------------- REALY_REQUIRE_DATA=1
# Tests skip when the reference data of ../shared/anchors is missing; their skip reasons say so
# ("reference data ... not found", "shared anchors ... not available", "menpo3d sample data
# unavailable"). With REALY_REQUIRE_DATA=1 (CI: .ci/run) such a skip is a failure instead, so that
# a CI machine without the data cannot pass by skipping. Other skips (no bpy, no blender binary)
# stay skips. New tests skipping for missing data should use a reason that matches DATA_SKIP.
REQUIRE_DATA = os.environ.get("REALY_REQUIRE_DATA", "0").strip() not in ("", "0")
DATA_SKIP = re.compile(r"reference data|anchors|sample data|data unavailable|data not found", re.IGNORECASE)


def _skip_reason(report) -> str:
    lr = report.longrepr
    if isinstance(lr, tuple) and len(lr) == 3:  # (path, line, "Skipped: reason")
        return str(lr[2])
    return str(lr)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    report = outcome.get_result()
    if REQUIRE_DATA and report.skipped and not hasattr(report, "wasxfail"):
        reason = _skip_reason(report)
        if DATA_SKIP.search(reason):
            report.outcome = "failed"
            report.longrepr = f"REALY_REQUIRE_DATA=1: reference data missing, the test cannot skip ({reason})"


def pytest_report_header(config):
    return [f"realy: cache {TEST_CACHE}" + (" (REALY_TEST_CACHE)" if os.environ.get("REALY_TEST_CACHE") else
                                             " (temporary)"),
            f"realy: REALY_REQUIRE_DATA={'1: missing reference data fails' if REQUIRE_DATA else '0'}"]


@pytest.fixture(scope="session")
def menpo_dir() -> Path:
    """menpo3d's data (template.ply/.ljson, the james scan): ../shared's copy, else the cached fetch."""
    if (ANCHORS / "menpo3d_data" / "james.obj").is_file():
        return ANCHORS / "menpo3d_data"
    from realy_build.data import menpo3d_data_dir

    try:
        return menpo3d_data_dir()
    except Exception as exc:  # pragma: no cover - offline machine without ../shared
        pytest.skip(f"menpo3d sample data unavailable ({exc})")


@dataclass(frozen=True)
class Bench:
    """A synthetic benchmark in the REALY layout (3 subjects, density 1) and its sample predictions."""

    root: Path
    predictions: Path
    realy_data: Path

    @property
    def keypoints(self) -> Path:
        return self.root / "REALY_HIFI3D_keypoints"

    @property
    def regions(self) -> Path:
        return self.root / "REALY_scan_region"

    @property
    def scale(self) -> Path:
        return self.root / "metrical_scale.txt"

    def gt_args(self, keypoints: Path | None = None, regions: Path | None = None,
                scale: Path | None = None) -> list[str]:
        return ["--REALY_HIFI3D_keypoints", str(keypoints or self.keypoints),
                "--REALY_scan_region", str(regions or self.regions),
                "--scale_path", str(scale or self.scale)]

    def hifi3d_args(self) -> list[str]:
        return ["--template_topology", "HIFI3D", "--template_dir", str(self.realy_data)]

    def args(self, prediction: Path | str | None = None, scale: Path | None = None) -> list[str]:
        """Ground truth, ``--prediction`` (default: the sample predictions) and the HIFI3D topology."""
        return [*self.gt_args(scale=scale), "--prediction", str(prediction or self.predictions), *self.hifi3d_args()]


@pytest.fixture(scope="session")
def synth_bench(tmp_path_factory) -> Bench:
    if not (REALY_DATA / "HIFI3D.obj").is_file() or not (REALY_DATA / "HIFI3D.txt").is_file():
        pytest.skip(f"reference data not found at {REALY_DATA}")
    from realy_build.cli import main as build_main

    root = tmp_path_factory.mktemp("synth_bench")
    pred_dir = root / "predictions"
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        code = build_main(["synth", "--template", "hifi3d", "--realy-data", str(REALY_DATA), "--out", str(root),
                           "-n", "3", "--seed", "5", "--density", "1", "--predictions", str(pred_dir), "--quiet"])
    assert code == 0
    assert sorted(p.name for p in pred_dir.glob("*.obj")) == ["1.obj", "2.obj", "3.obj"]
    return Bench(root=root, predictions=pred_dir, realy_data=REALY_DATA)


@dataclass
class Run:
    """One in-process ``realy-eval`` run: exit code, captured output, and its output folder."""

    code: int
    out: str
    err: str
    save: Path

    @property
    def results(self) -> dict:
        return json.loads((self.save / "results.json").read_text())

    @property
    def subjects(self) -> dict[str, dict]:
        return {s["subject"]: s for s in self.results["subjects"]}


def run_cli(argv: list[str], save: Path) -> Run:
    """Run ``realy_eval.cli.main`` in-process with ``--save save --quiet``, capturing stdout and stderr.

    Used by module-scoped fixtures, where pytest's function-scoped ``capsys`` is not available.
    """
    from realy_eval.cli import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main([*argv, "--save", str(save), "--quiet"])
    return Run(code, out.getvalue(), err.getvalue(), save)


@pytest.fixture(scope="session")
def realy_eval():
    """The :func:`run_cli` runner, as a fixture (usable from module-scoped fixtures)."""
    return run_cli
