"""Two agents compared route by route: the mean difference of their driving scores with a confidence
interval over routes.

Two runs on the same suite meet the same routes, traffic and seeds, so their scores are paired; the
interval is Student's t over the per-route differences. It measures how much the suite's choice of
routes could move the difference, not how much a second training of either model would (that needs
several trainings, docs/training.md).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from scipy import stats


class TooFewRoutes(ValueError):
    """Fewer than two routes scored by both agents: no interval can be given."""


@dataclass(frozen=True)
class PairedDifference:
    """first - second over the routes both scored: `routes` of them, the mean difference with its
    two-sided `confidence` interval [low, high], and how many routes each agent scored higher on."""

    routes: int
    mean: float
    low: float
    high: float
    confidence: float
    first_higher: int
    second_higher: int


def paired_difference(
    first: Mapping[str, float], second: Mapping[str, float], confidence: float = 0.95
) -> PairedDifference:
    """Driving scores by route id of two agents -> their paired difference (routes missing from either
    are left out). Needs at least two common routes; an interval of zero width when all differences are
    equal."""
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must lie in (0, 1), got {confidence}")
    common = sorted(first.keys() & second.keys())
    if len(common) < 2:
        raise TooFewRoutes(f"a paired difference needs two routes scored by both agents, got {len(common)}")
    diff = np.array([first[r] - second[r] for r in common], dtype=float)
    mean = float(diff.mean())
    half = stats.t.ppf(0.5 + confidence / 2, len(diff) - 1) * diff.std(ddof=1) / math.sqrt(len(diff))
    return PairedDifference(
        routes=len(diff),
        mean=mean,
        low=mean - float(half),
        high=mean + float(half),
        confidence=confidence,
        first_higher=int((diff > 0).sum()),
        second_higher=int((diff < 0).sum()),
    )
