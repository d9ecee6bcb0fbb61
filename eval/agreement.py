"""Does a benchmark measure what another one (the truth) measures? Per-region means of several
methods on both, compared number by number and as rankings.

Used by the demo (its side-by-side table), the pipeline tests and the benchmarks, to judge a
benchmark built from raw scans against the exact truth of the same subjects:

* :func:`within`: ``|built - truth| <= max(rel * truth, abs_mm)`` per method and region;
* :func:`ranking_agreement`: per region, Kendall's tau between the two benchmarks' orderings of
  the methods over the pairs whose truth means differ by more than ``min_relative_gap`` (pairs the
  truth itself hardly separates are left out: their order is noise), and the orderings themselves.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations

#: the contract of issue 25: a built benchmark's regional means within max(10 %, 0.05 mm) of the truth's
RELATIVE_TOLERANCE = 0.10
ABSOLUTE_TOLERANCE_MM = 0.05
#: pairs of methods whose truth means differ by more than this (relative) are the ones ranked
MIN_RELATIVE_GAP = 0.10


def within(truth: float, built: float, rel: float = RELATIVE_TOLERANCE, abs_mm: float = ABSOLUTE_TOLERANCE_MM) -> bool:
    return abs(built - truth) <= max(rel * abs(truth), abs_mm)


@dataclass
class RegionRanking:
    region: str
    truth_order: list[str]  # methods, best (lowest mean) first
    built_order: list[str]
    pairs: int  # pairs the truth separates by more than the gap
    concordant: int
    discordant: int

    @property
    def tau(self) -> float:
        """Kendall's tau over the compared pairs (1: the same order; nan when no pair is compared)."""
        return (self.concordant - self.discordant) / self.pairs if self.pairs else float("nan")

    @property
    def agree(self) -> bool:
        return self.discordant == 0


def ranking_agreement(truth: dict[str, dict[str, float]], built: dict[str, dict[str, float]], regions,
                      min_relative_gap: float = MIN_RELATIVE_GAP) -> list[RegionRanking]:
    """``truth[method][region]`` and ``built[method][region]`` (mean mm): one :class:`RegionRanking`
    per region."""
    methods = [m for m in truth if m in built]
    out = []
    for r in regions:
        conc = disc = n = 0
        for a, b in combinations(methods, 2):
            ta, tb = truth[a][r], truth[b][r]
            if abs(ta - tb) <= min_relative_gap * min(ta, tb):
                continue
            n += 1
            if (ta - tb) * (built[a][r] - built[b][r]) > 0:
                conc += 1
            else:
                disc += 1
        out.append(RegionRanking(r, sorted(methods, key=lambda m: truth[m][r]),
                                 sorted(methods, key=lambda m: built[m][r]), n, conc, disc))
    return out
