"""What a synthetic benchmark is made of: its options (shape variation, scan, layout) and the
ground truth records of its subjects."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..core.mesh import Mesh
from ..core.transforms import Similarity
from ..template_masks import FACE_MARGIN_MM

SYNTH_FORMAT = "realy-synth/1"
SYNTH_JSON = "synth.json"
MIN_METRICAL_SCALE_LINES = 2  # the official REALY code indexes metrical_scale.txt as an array
MAX_JITTER = 0.2  # lattice jitter bound that keeps every sub-triangle's orientation
NPZ_DATE = (1980, 1, 1, 0, 0, 0)  # fixed zip timestamp: regions.npz is byte-identical across runs

# What a benchmark may ask for: the CLI's flags and generate_benchmark refuse values outside (a
# density of 9 already gives 81x the template's face triangles; more would not fit in memory).
MAX_SUBJECTS = 10_000
MAX_DENSITY = 8
MAX_HOLES = 100
MAX_NOISE_MM = 10.0  # Gaussian scan noise; a real scanner's is about 0.1 mm


# ------------------------------------------------------------------------------------- options


@dataclass(frozen=True)
class Bump:
    """One region-level shape parameter: a Gaussian displacement field (amplitude ~ N(0, sd), in mm).

    ``centres`` holds one or two keypoint groups (two = a left/right pair sharing one amplitude, with
    ``asymmetry`` relative jitter each); a centre is the mean of its keypoints plus ``offset_mm`` in
    the face frame (x lateral, y up, z forward), snapped forward onto the skin. ``direction`` is
    ``"normal"`` (smoothed surface normal at the centre) or ``"lateral"`` (away from the midline).
    """

    name: str
    centres: tuple[tuple[int, ...], ...]
    sigma_mm: float
    amplitude_sd_mm: float
    direction: str = "normal"
    offset_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    asymmetry: float = 0.2


# Region-level shape parameters: nose length/width, lips, brow ridge, cheek fullness, ... Only iBUG-68
# keypoints are used, so 68-keypoint templates (menpo3d) work too. The mouth's spreads follow adult
# norms: lip protrusion about 2 mm standard deviation (Ricketts' E-line norms, upper and lower lip
# each "x +- 2 mm" behind the line) and mouth width ch-ch about 3.4 mm (Farkas' anthropometric
# norms), i.e. 1.7 mm per corner.
DEFAULT_BUMPS: tuple[Bump, ...] = (
    Bump("nose_projection", ((30,),), sigma_mm=10.0, amplitude_sd_mm=2.0),
    Bump("nose_bridge", ((27, 28),), sigma_mm=9.0, amplitude_sd_mm=1.2),
    Bump("nose_width", ((31,), (35,)), sigma_mm=7.0, amplitude_sd_mm=1.0, direction="lateral"),
    Bump("upper_lip", ((51,),), sigma_mm=8.0, amplitude_sd_mm=2.0),
    Bump("lower_lip", ((57,),), sigma_mm=8.0, amplitude_sd_mm=2.0),
    Bump("mouth_width", ((48,), (54,)), sigma_mm=7.0, amplitude_sd_mm=1.7, direction="lateral"),
    Bump("brow_ridge", ((19,), (24,)), sigma_mm=12.0, amplitude_sd_mm=1.2),
    Bump("glabella", ((21, 22),), sigma_mm=10.0, amplitude_sd_mm=1.0),
    Bump("forehead", ((19, 24),), sigma_mm=25.0, amplitude_sd_mm=1.5, offset_mm=(0.0, 30.0, 0.0)),
    Bump("cheek_fullness", ((2, 41, 48), (14, 46, 54)), sigma_mm=16.0, amplitude_sd_mm=1.8),
    Bump("chin", ((8,),), sigma_mm=14.0, amplitude_sd_mm=1.5),
    Bump("jaw_width", ((4,), (12,)), sigma_mm=18.0, amplitude_sd_mm=1.5, direction="lateral"),
)


@dataclass(frozen=True)
class SynthOptions:
    """Everything that shapes a synthetic benchmark; all lengths in millimetres unless named otherwise."""

    density: int = 3  # each face edge split into `density` segments: ~density**2 x template face vertices
    noise_mm: float = 0.0  # Gaussian noise of scan vertices along the scan normal (standard deviation)
    holes: int = 0  # random disk-shaped holes per scan (centres inside the four regions)
    hole_radius_mm: tuple[float, float] = (4.0, 8.0)
    jitter: float = 0.2  # in-surface jitter of new scan vertices, fraction of a sub-edge (<= 0.2: no flips)
    face_margin_mm: float = FACE_MARGIN_MM  # the scan covers the four regions plus this margin (cavities excluded)
    mm_per_unit: float | None = None  # template mm per unit; None: from the outer eye corners
    size_factor_range: tuple[float, float] = (0.9, 1.1)  # subject size -> mm_per_unit = base x factor
    scale_sd: float = 0.025  # global anisotropic scale per face axis: 1 + N(0, sd), clipped to the limit
    scale_limit: float = 0.05
    global_rbf_count: int = 6  # smooth low-frequency deformation: Gaussian RBFs with random 3D offsets
    global_rbf_sigma_mm: float = 50.0
    global_rbf_amplitude_sd_mm: float = 1.5
    bumps: tuple[Bump, ...] = DEFAULT_BUMPS
    amplitude_limit_sd: float = 2.5  # every random amplitude is clipped to this many standard deviations
    raw_scale_range: tuple[float, float] = (0.5, 2.0)  # raw scan = s R x + t
    raw_translation_mm: float = 500.0
    precision: int = 10  # decimals in retopo / scan / region OBJs (scan vertices lie on S_L to ~1e-10)
    raw_precision: int = 8

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    def check(self) -> SynthOptions:
        """The options when every number is usable (type, finite, in range); else a one-line
        :class:`~realy_build.core.errors.UsageError` naming the option."""
        from ..core.guard import check_number

        check_number(self.density, "density", minimum=1, maximum=MAX_DENSITY, integer=True)
        check_number(self.noise_mm, "noise_mm", minimum=0.0, maximum=MAX_NOISE_MM)
        check_number(self.holes, "holes", minimum=0, maximum=MAX_HOLES, integer=True)
        check_number(self.jitter, "jitter", minimum=0.0, maximum=MAX_JITTER)
        check_number(self.face_margin_mm, "face_margin_mm", minimum=0.0, maximum=1000.0)
        if self.mm_per_unit is not None:
            check_number(self.mm_per_unit, "mm_per_unit", minimum=0.0, min_open=True)
        low, high = (check_number(r, "hole_radius_mm", minimum=0.0, min_open=True) for r in self.hole_radius_mm)
        if low > high:
            from ..core.errors import UsageError

            raise UsageError(f"hole_radius_mm must be (smallest, largest), got {self.hole_radius_mm}")
        for r in self.size_factor_range + self.raw_scale_range:
            check_number(r, "a scale range", minimum=0.0, min_open=True)
        check_number(self.raw_translation_mm, "raw_translation_mm", minimum=0.0)
        check_number(self.precision, "precision", minimum=1, maximum=17, integer=True)
        check_number(self.raw_precision, "raw_precision", minimum=1, maximum=17, integer=True)
        return self


# ------------------------------------------------------------------------------- result types


@dataclass
class RegionTruth:
    """One region crop of a scan: which scan vertices it holds and where they lie on ``S_L``."""

    scan_vertices: np.ndarray  # (r,) indices into scan.obj, in region-OBJ vertex order
    tri: np.ndarray  # (r,) S_L (template) triangle of each region vertex
    bary: np.ndarray  # (r, 3) barycentric weights in that triangle (noise-free foot point)
    template_vertices: np.ndarray  # template vertex indices of the region
    n_faces: int


@dataclass
class SubjectTruth:
    """What one synthetic subject is, in memory (the scan itself is only on disk: ``ground_truth_dir``)."""

    subject_id: str
    mm_per_unit: float  # mm per scan unit
    size_factor: float
    retopo: Mesh  # S_L, aligned frame, template topology
    keypoints: np.ndarray  # (k, 3) keypoints of S_L
    raw_transform: Similarity  # scan_raw = scale R scan + t (realy_build.core.transforms)
    regions: dict[str, RegionTruth]
    n_scan_vertices: int
    n_scan_faces: int
    ground_truth_dir: Path
    shape_parameters_mm: dict[str, list[float]] = field(default_factory=dict)
