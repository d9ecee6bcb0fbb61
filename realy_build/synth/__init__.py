"""Synthetic REALY-style benchmarks whose ground truth is known exactly.

For each subject this module makes what the REALY paper starts from, but with nothing unknown:

* ``S_L`` (``retopo``): the template deformed by a seeded, smooth (C-infinity: sums of Gaussians and
  a linear map), plausible shape variation, in the template's topology with its UVs;
* ``S_H`` (``scan``): the facial part of ``S_L`` subdivided (every triangle split into
  ``density**2`` triangles, new vertices jittered *within* ``S_L``'s surface), so every scan vertex
  has a known exact correspondence (``S_L`` triangle, barycentric weights); optionally noise along
  the normal and disk-shaped holes;
* the REALY layout (keypoints, region crops, ``metrical_scale.txt``) in the aligned frame, plus a
  ``ground_truth/`` folder with everything needed to test the later stages (alignment, wrapping,
  masks, evaluation) against exact answers.

Units. The template's units are the benchmark's "scan units" (REALY normalises its scans to the
HIFI3D template space). Millimetres per unit are estimated from the outer eye corners (iBUG
keypoints 36 and 45) with an adult exocanthion distance of :data:`OUTER_EYE_DISTANCE_MM` (90 mm,
Farkas' anthropometric mean; HIFI3D: 9.266 units -> 9.71 mm/unit; REALY's own 100 metrical scales
average 8.95 mm/unit). Each subject gets its own ``mm_per_unit`` = base mm/unit x a size factor
in ``size_factor_range``: a bigger person normalised to template size. Every amplitude below is in
millimetres and converted with the subject's own metrical scale.
"""

from .layout import (
    SYNTH_OWNER,
    benchmark_root_problem,
    check_benchmark_root,
    generate_benchmark,
    has_default_shape_model,
    read_subject_truth,
    read_truths,
    save_npz_deterministic,
)
from .options import DEFAULT_BUMPS, SYNTH_FORMAT, SYNTH_JSON, Bump, RegionTruth, SubjectTruth, SynthOptions
from .predictions import PREDICTION_KINDS, SamplePrediction, make_region_swap_prediction, make_sample_predictions

__all__ = ["DEFAULT_BUMPS", "PREDICTION_KINDS", "SYNTH_FORMAT", "SYNTH_JSON", "SYNTH_OWNER", "Bump", "RegionTruth",
           "SamplePrediction", "SubjectTruth", "SynthOptions", "benchmark_root_problem", "check_benchmark_root",
           "generate_benchmark", "has_default_shape_model",
           "make_region_swap_prediction", "make_sample_predictions", "read_subject_truth", "read_truths",
           "save_npz_deterministic"]
