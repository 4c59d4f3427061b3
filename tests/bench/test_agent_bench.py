"""Radar's share of the agent step as bench/agent.py estimates it, on hand-made step times."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from bench.agent import goal_verdict, radar_share  # noqa: E402


def test_a_constant_ratio_is_the_share_whatever_the_machine_s_drift():
    camera = [0.080, 0.120, 0.095, 0.140]  # the machine's speed drifting from step to step
    share = radar_share(camera, [1.2 * c for c in camera])
    assert math.expm1(share.mean) == pytest.approx(0.2)
    assert math.expm1(share.low) == pytest.approx(0.2) and math.expm1(share.high) == pytest.approx(0.2)
    assert goal_verdict(share, 0.25) == "met"
    assert goal_verdict(share, 0.1) == "missed"


def test_the_interval_is_student_t_over_the_log_ratios():
    ratios = [1.1, 1.4, 1.1, 1.4]
    share = radar_share([0.1] * 4, [0.1 * r for r in ratios])
    logs = [math.log(r) for r in ratios]
    mean = sum(logs) / 4
    sd = math.sqrt(sum((x - mean) ** 2 for x in logs) / 3)
    half = 3.182446305284263 * sd / 2  # t(0.975, 3 degrees of freedom) * sd / sqrt(4)
    assert share.mean == pytest.approx(mean)
    assert (share.low, share.high) == (pytest.approx(mean - half), pytest.approx(mean + half))
    assert goal_verdict(share, 0.25) == "undecided"  # +25 % lies inside the interval, [-0.6 %, +54.9 %]
    assert math.expm1(share.low) == pytest.approx(-0.006, abs=5e-4)
    assert math.expm1(share.high) == pytest.approx(0.549, abs=5e-4)


def test_a_share_whose_whole_interval_lies_above_the_goal_misses_it():
    ratios = [1.30, 1.34, 1.30, 1.34]  # geometric mean 1.320, interval about [1.284, 1.357]
    share = radar_share([0.1] * 4, [0.1 * r for r in ratios])
    assert goal_verdict(share, 0.25) == "missed"
    assert goal_verdict(share, 0.30) == "undecided"  # mean above the goal, lower end below it
    assert goal_verdict(share, 0.36) == "met"


def test_unpaired_step_times_are_refused():
    with pytest.raises(ValueError, match="paired steps needed, got 3 camera-only and 2 radar"):
        radar_share([0.1, 0.1, 0.1], [0.1, 0.1])
