"""Evaluation outputs: REALY_error.txt, results.json/.csv, the summary, error maps and plots.

Every file is written atomically (a temporary file renamed into place), so an interrupted run
leaves either the previous file or none, never half of one; ``realy-eval`` writes them all into a
staging folder first and moves them into ``--save`` at the end.

Every subject name and message is one line of printable text before it reaches a file: a control
character in a prediction's file name (a newline, a tab) is written escaped (``\\n``, ``\\t``),
so it can never split a line of REALY_error.txt, results.csv or summary.txt.
"""

from __future__ import annotations

import csv
import io
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from realy_build import provenance
from realy_build.core.colormap import error_colors_u8
from realy_build.core.errors import printable
from realy_build.core.fileio import atomic_path, write_text_atomic
from realy_build.core.mesh import Mesh
from realy_build.core.ply import write_ply

from .protocol import REGIONS

#: error maps colour 0 mm .. this many mm from blue to red (values above are clipped)
ERROR_MAP_MAX_MM = 4.0


@dataclass
class SubjectRecord:
    """What the report needs of one evaluated (or failed) prediction."""

    subject: str
    subject_id: int | None
    status: str  # "ok" or "failed"
    message: str = ""  # why it failed, or a note on an evaluated subject (a partial scan)
    errors_mm: dict[str, float] = field(default_factory=dict)
    details: dict[str, dict] = field(default_factory=dict)  # per region: gICP/rICP errors, iterations
    seconds: float = 0.0
    vertex_errors_mm: dict[str, np.ndarray] = field(default_factory=dict, repr=False)
    mm_per_unit: float | None = None  # the metrical scale the subject was measured with

    def __post_init__(self) -> None:  # names and messages go into line-based files: one printable line
        self.subject = printable(self.subject)
        self.message = printable(self.message)

    @property
    def all_mm(self) -> float:
        return float(np.mean([self.errors_mm[r] for r in REGIONS])) if self.status == "ok" else float("nan")

    def to_json(self) -> dict:
        d = {"subject": self.subject, "subject_id": self.subject_id, "status": self.status, "message": self.message,
             "seconds": round(self.seconds, 3)}
        if self.status == "ok":
            d["errors_mm"] = {r: self.errors_mm[r] for r in REGIONS}
            d["all_mm"] = self.all_mm
            d["mm_per_unit"] = self.mm_per_unit
            d["regions"] = self.details
        return d


def summarize(records: list[SubjectRecord]) -> dict:
    """Mean, median and std (ddof=1) per region over the evaluated subjects; "all" = mean of the
    four regional means (as REALY reports it), with its median and std over per-subject means."""
    ok = [r for r in records if r.status == "ok"]
    out: dict[str, dict] = {}
    for region in REGIONS:
        vals = np.array([r.errors_mm[region] for r in ok])
        out[region] = _stats(vals)
    per_subject_all = np.array([r.all_mm for r in ok])
    out["all"] = _stats(per_subject_all)
    if ok:
        out["all"]["mean"] = float(np.mean([out[r]["mean"] for r in REGIONS]))
    return {"n_evaluated": len(ok), "n_failed": len(records) - len(ok), "regions": out}


def _stats(vals: np.ndarray) -> dict:
    if vals.size == 0:
        return {"mean": float("nan"), "median": float("nan"), "std": float("nan")}
    return {"mean": float(vals.mean()), "median": float(np.median(vals)),
            "std": float(vals.std(ddof=1)) if vals.size > 1 else float("nan")}


def format_summary(summary: dict, protocol: str) -> str:
    cols = list(REGIONS) + ["all"]
    lines = [f"REALY evaluation ({protocol} protocol): {summary['n_evaluated']} evaluated, "
             f"{summary['n_failed']} failed; errors in mm",
             f"{'':8s}" + "".join(f"{c:>10s}" for c in cols)]
    for stat in ("mean", "median", "std"):
        lines.append(f"{stat:8s}" + "".join(f"{summary['regions'][c][stat]:10.3f}" for c in cols))
    return "\n".join(lines) + "\n"


def realy_error_txt(records: list[SubjectRecord]) -> str:
    """The official file: ``subject\\t\\tnose\\tmouth\\tforehead\\tcheek``, values cut to 9 characters."""
    out = io.StringIO()
    for r in records:
        if r.status != "ok":
            continue
        out.write(r.subject + "\t")
        for region in REGIONS:
            out.write("\t" + str(float(r.errors_mm[region]))[:9])
        out.write("\n")
    return out.getvalue()


CSV_FIELDS = ["subject", "subject_id", "status", "region", "error_mm", "gicp_h2p_mm", "gicp_p2h_mm",
              "ricp_h2p_mm", "ricp_p2h_mm", "ricp_iterations", "nicp_steps", "message"]


def results_csv(records: list[SubjectRecord]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=CSV_FIELDS, lineterminator="\n")
    w.writeheader()
    for r in records:
        if r.status != "ok":
            w.writerow({"subject": r.subject, "subject_id": r.subject_id, "status": r.status, "message": r.message})
            continue
        for region in REGIONS:
            d = r.details.get(region, {})
            w.writerow({"subject": r.subject, "subject_id": r.subject_id, "status": r.status, "region": region,
                        "error_mm": f"{r.errors_mm[region]:.6f}",
                        **{k: (f"{d[k]:.6f}" if isinstance(d.get(k), float) else d.get(k, ""))
                           for k in CSV_FIELDS[5:11]}, "message": ""})
        w.writerow({"subject": r.subject, "subject_id": r.subject_id, "status": r.status, "region": "all",
                    "error_mm": f"{r.all_mm:.6f}"})
    return buf.getvalue()


def error_colors(err_mm: np.ndarray, max_mm: float = ERROR_MAP_MAX_MM) -> np.ndarray:
    """uint8 RGB per vertex: 0 mm blue through red at ``max_mm`` ('jet', the colour map the Blender
    add-on's heat-map uses: :mod:`realy_build.core.colormap`)."""
    return error_colors_u8(err_mm, max_mm)


def write_error_map(path: Path, region: Mesh, err_mm: np.ndarray) -> None:
    """A PLY of the scan region with per-vertex ``error_mm`` and its colour."""
    write_ply(path, region, vertex_colors_u8=error_colors(err_mm), vertex_scalars={"error_mm": err_mm})


def _savefig(fig, path: Path) -> None:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=120, bbox_inches="tight")


def plot_region_bars(records: list[SubjectRecord], path: Path) -> None:
    """Grouped bars: each subject's error per region, with the mean of each region."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ok = [r for r in records if r.status == "ok"]
    if not ok:
        return
    x = np.arange(len(ok))
    width = 0.8 / len(REGIONS)
    fig, ax = plt.subplots(figsize=(max(6.0, 0.45 * len(ok) + 2), 4))
    for k, region in enumerate(REGIONS):
        vals = [r.errors_mm[region] for r in ok]
        bars = ax.bar(x + (k - 1.5) * width, vals, width, label=f"{region} (mean {np.mean(vals):.3f})")
        ax.axhline(np.mean(vals), color=bars.patches[0].get_facecolor(), lw=0.8, ls="--")
    ax.set_xticks(x, [r.subject for r in ok], rotation=90 if len(ok) > 20 else 0)
    ax.set_xlabel("subject")
    ax.set_ylabel("bICP error (mm)")
    ax.set_title("Per-region error per subject (dashed: region mean)")
    ax.legend(fontsize=8)
    _savefig(fig, path)
    plt.close(fig)


def plot_error_histogram(records: list[SubjectRecord], path: Path) -> None:
    """Histogram of per-vertex errors over all subjects, one curve per region."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ok = [r for r in records if r.status == "ok" and r.vertex_errors_mm]
    if not ok:
        return
    fig, ax = plt.subplots(figsize=(6, 4))
    top = max(float(np.percentile(np.concatenate([r.vertex_errors_mm[g] for r in ok for g in REGIONS]), 99.5)), 1e-6)
    bins = np.linspace(0, top, 60)
    for region in REGIONS:
        vals = np.concatenate([r.vertex_errors_mm[region] for r in ok])
        ax.hist(vals, bins=bins, histtype="step", lw=1.5, density=True,
                label=f"{region} (median {np.median(vals):.3f} mm)")
    ax.set_xlabel("per-vertex error (mm)")
    ax.set_ylabel("density")
    ax.set_title("Distribution of per-vertex bICP errors")
    ax.legend(fontsize=8)
    _savefig(fig, path)
    plt.close(fig)


def write_reports(save: Path, records: list[SubjectRecord], protocol: str, meta: dict, plots: bool = True) -> dict:
    """Write every summary file into ``save``; returns the summary."""
    save.mkdir(parents=True, exist_ok=True)
    summary = summarize(records)
    noted = [r for r in records if r.status == "ok" and r.message]
    summary["notes"] = {r.subject: r.message for r in noted}
    write_text_atomic(save / "REALY_error.txt", realy_error_txt(records))
    write_text_atomic(save / "results.csv", results_csv(records))
    write_text_atomic(save / "results.json", json.dumps(
        {**meta, "protocol": protocol, "summary": summary, "subjects": [r.to_json() for r in records],
         "made_by": provenance()},
        indent=1, allow_nan=True) + "\n")
    text = format_summary(summary, protocol)
    failed = [r for r in records if r.status != "ok"]
    if failed:
        text += f"failed ({len(failed)}):\n" + "".join(f"  {r.message}\n" for r in failed)
    if noted:
        text += f"notes ({len(noted)}):\n" + "".join(f"  subject {r.subject}: {r.message}\n" for r in noted)
    write_text_atomic(save / "summary.txt", text)
    write_text_atomic(save / "summary.json", json.dumps(summary, indent=1) + "\n")
    if plots:
        plot_region_bars(records, save / "per_region_errors.png")
        plot_error_histogram(records, save / "error_histogram.png")
    return summary
