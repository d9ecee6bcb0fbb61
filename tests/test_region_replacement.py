"""The paper's region-replacement experiment (Tables 3 and 4) on synthetic subjects.

For every region, subject A's S_L gets that region from subject B (B's vertices in the common
template frame, blended over two rings); the prediction is evaluated against A's scan. The
evaluation must blame the replaced region, and region-wise alignment must beat global alignment.
The same setting as ``benchmarks/region_replacement.py`` (5 subjects, seed 3, density 2), whose
table is in BENCHMARKS.md.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from realy_build.replacement import run_experiment
from realy_eval.pipeline import load_topology
from realy_eval.protocol import REALY, REGIONS

ANCHORS = Path(__file__).resolve().parents[2] / "shared" / "anchors"
REALY_DATA = ANCHORS / "realy_data"


@pytest.fixture(scope="module")
def rows(tmp_path_factory):
    if not (REALY_DATA / "HIFI3D.obj").is_file():
        pytest.skip("reference data ../shared/anchors not present")
    from realy_build.cli import main
    from realy_build.template_masks import load_template_masks

    root = tmp_path_factory.mktemp("replacement")
    assert main(["synth", "--template", "hifi3d", "--realy-data", str(REALY_DATA), "--out", str(root), "-n", "5",
                 "--seed", "3", "--density", "2", "--quiet"]) == 0
    topology = load_topology("HIFI3D", REALY_DATA)
    masks = load_template_masks(root / "template_masks", topology.mesh.n_vertices, faces=topology.mesh.faces)
    return run_experiment(root, topology, masks, REALY)


def _mean(rows, replaced, table, method, region=None):
    sel = [r for r in rows if r.replaced == replaced]
    if region is None:
        return float(np.mean([r.mean(table, method) for r in sel]))
    return float(np.mean([getattr(r, table)[method][region] for r in sel]))


@pytest.mark.slow
@pytest.mark.parametrize("replaced", REGIONS)
def test_replaced_region_has_the_largest_error(rows, replaced):
    err = {r: _mean(rows, replaced, "errors_mm", "bICP", r) for r in REGIONS}
    assert err[replaced] == max(err.values()), err


@pytest.mark.slow
@pytest.mark.parametrize("replaced", REGIONS)
def test_replaced_region_error_is_twice_the_others(rows, replaced):
    """The mouth is the tight one (2.17x, BENCHMARKS.md): the cheek overlaps it and its rICP is
    weighted by 14 mouth keypoints, so a replaced mouth also raises the cheek's error."""
    err = {r: _mean(rows, replaced, "errors_mm", "bICP", r) for r in REGIONS}
    others = [err[r] for r in REGIONS if r != replaced]
    assert err[replaced] >= 2.0 * np.mean(others), err


@pytest.mark.slow
@pytest.mark.parametrize("replaced", REGIONS)
def test_region_wise_alignment_and_correspondences(rows, replaced):
    align = {m: _mean(rows, replaced, "alignment_mm", m) for m in ("gICP", "rICP")}
    corr = {m: _mean(rows, replaced, "correspondence_mm", m) for m in ("gICP", "rICP", "bICP")}
    assert align["rICP"] < align["gICP"], align
    assert corr["gICP"] > corr["rICP"], corr
    assert corr["bICP"] <= 1.02 * corr["rICP"], corr
