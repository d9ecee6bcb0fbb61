"""``realy-eval --protocol realy`` against numbers measured with the official REALY code.

The case is the first two subjects of ``benchmarks/compare_official.py``'s default run
(benchmarks/parity_case.py: ``realy-build synth --template hifi3d --seed 7 --density 2``, HIFI3D
predictions = perturbed S_L in a random frame, ``make_sample_predictions(kind="perturbed", seed=7)``).
It is regenerated here and evaluated with our realy protocol; every per-region error must be
within 1 % (relative) of the official one.

OFFICIAL comes from ``.venv/bin/python benchmarks/compare_official.py`` run on 2026-12-22 against
the official code github czh-98/REALY at commit 3f13e9adcac8cbcfd4ac7db23e2c7c4f63174e8a
(main.py and utils/*.py byte-identical to that commit), numbers as written in its REALY_error.txt.

The synthetic case depends on the project's generators (realy_build/synth/, the region masks of
realy_build/template_masks.py and the region cut of realy_build/core/region_cut.py). INPUT_SHA256
pins the exact bytes the official code was run on; if they change, the official numbers no longer
apply and the test fails with a message saying so: rerun compare_official.py and update OFFICIAL and INPUT_SHA256 (see
/tmp/realy_compare/compare.json: runs.HIFI3D.official.errors_mm and runs.HIFI3D.fingerprints).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

ANCHORS = Path(__file__).resolve().parents[2] / "shared" / "anchors"
REALY_DATA = ANCHORS / "realy_data"
BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"
REGIONS = ("nose", "mouth", "forehead", "cheek")
TOLERANCE_PCT = 1.0

pytestmark = [
    pytest.mark.skipif(not (REALY_DATA / "HIFI3D.obj").is_file(), reason=f"reference data not found at {REALY_DATA}"),
    pytest.mark.slow,  # ~20 s: synthesis of 2 subjects (~4 s) + their evaluation (~16 s)
]

# Official REALY (czh-98/REALY @ 3f13e9a) per-region errors in mm, from compare_official.py on 2026-12-22
# (re-measured after the generator took the masks stage's region cut, issue 25:
# `compare_official.py -n 2 --topologies HIFI3D`; ours agreed to 0.0024 %).
OFFICIAL = {
    "1": {"nose": 0.459133, "mouth": 0.9492598, "forehead": 0.25403, "cheek": 0.4664873},
    "2": {"nose": 0.4795335, "mouth": 0.4360978, "forehead": 0.1974854, "cheek": 0.3079919},
}
# SHA-256 of each subject's inputs (keypoints, 4 regions, metrical scale, prediction), parity_case.subject_fingerprint.
INPUT_SHA256 = {
    "1": "76774f980f544885c4d194e9623305b953bf777f49cf275713f3b5cc01f70bde",
    "2": "e85f1ab2742bc6ac3326a68249b65cfc0477cced345082caa6f1d0d3f93fe162",
}


@pytest.fixture(scope="module")
def parity_case():
    sys.path.insert(0, str(BENCHMARKS))
    try:
        import parity_case as pc
    finally:
        sys.path.remove(str(BENCHMARKS))
    return pc


@pytest.fixture(scope="module")
def case(parity_case, tmp_path_factory):
    work = tmp_path_factory.mktemp("official_parity")
    root, ids, preds = parity_case.build_case(work, n_subjects=len(OFFICIAL), topologies=("HIFI3D",),
                                              realy_data=REALY_DATA)
    return work, root, ids, preds["HIFI3D"]


def test_case_is_the_measured_one(parity_case, case):
    _, root, ids, pred = case
    assert ids == list(OFFICIAL)
    got = {sid: parity_case.subject_fingerprint(root, pred / f"{sid}.obj", sid) for sid in ids}
    changed = [sid for sid in ids if got[sid] != INPUT_SHA256[sid]]
    if changed:
        pytest.fail(f"the generated parity case changed for subject(s) {', '.join(changed)} (realy_build/synth.py or "
                    "the template masks changed since the official numbers were measured), so OFFICIAL no longer "
                    "applies: rerun `.venv/bin/python benchmarks/compare_official.py` and update OFFICIAL and "
                    f"INPUT_SHA256 in {Path(__file__).name}. New fingerprints: {got}")


def test_realy_protocol_matches_official(parity_case, case):
    from realy_eval.cli import main as realy_eval

    work, root, ids, pred = case
    save = work / "ours"
    rc = realy_eval(["--REALY_HIFI3D_keypoints", str(root / parity_case.KEYPOINT_DIR),
                     "--REALY_scan_region", str(root / parity_case.REGION_DIR), "--prediction", str(pred),
                     "--template_topology", "HIFI3D", "--template_dir", str(REALY_DATA),
                     "--scale_path", str(root / parity_case.SCALE_FILE), "--save", str(save),
                     "--protocol", "realy", "--no_plots", "--no_error_maps", "--quiet"])
    assert rc == 0
    ours = {s["subject"]: s["errors_mm"] for s in json.loads((save / "results.json").read_text())["subjects"]}
    # the official REALY_error.txt format too (values cut to 9 characters)
    assert set(parity_case.parse_realy_error(save / "REALY_error.txt")) == set(ids)
    stale = [sid for sid in ids
             if parity_case.subject_fingerprint(root, pred / f"{sid}.obj", sid) != INPUT_SHA256[sid]]
    if stale:
        pytest.skip(f"inputs of subject(s) {', '.join(stale)} changed; see test_case_is_the_measured_one")
    rel = {(sid, r): 100.0 * (ours[sid][r] - OFFICIAL[sid][r]) / OFFICIAL[sid][r] for sid in ids for r in REGIONS}
    bad = {k: f"ours {ours[k[0]][k[1]]:.7f} vs official {OFFICIAL[k[0]][k[1]]:.7f} ({v:+.3f} %)"
           for k, v in rel.items() if abs(v) > TOLERANCE_PCT}
    assert not bad, f"realy protocol differs from the official REALY code by more than {TOLERANCE_PCT} %: {bad}"
