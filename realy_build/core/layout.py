"""Names of the REALY benchmark layout and of its regions: one home for every folder and file name.

A benchmark folder, as REALY ships it and as this suite writes it::

    REALY_HIFI3D_keypoints/<id>.obj      85 keypoints on the scan (``v`` rows)
    REALY_scan_region/<id>/<region>.obj  the four region meshes cut from the scan
    REALY_image/                         rendered views
    metrical_scale.txt                   line <id>: millimetres per scan unit
    ground_truth/<id>/                   (synthetic benchmarks only) the true S_L, scan, shape

No imports beyond the standard library: this module is imported inside Blender's own Python.
"""

from __future__ import annotations

#: The four evaluation regions, in REALY's order.
REGIONS: tuple[str, ...] = ("nose", "mouth", "forehead", "cheek")
#: Template vertex sets that are never part of a scan (kept out of the regions and of the wrap).
CAVITIES: tuple[str, ...] = ("eyeballs", "nostrils", "mouth_cavity")

KEYPOINT_DIR = "REALY_HIFI3D_keypoints"
REGION_DIR = "REALY_scan_region"
IMAGE_DIR = "REALY_image"
GROUND_TRUTH_DIR = "ground_truth"
METRICAL_SCALE_FILE = "metrical_scale.txt"
