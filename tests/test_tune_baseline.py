"""The derivative-free baseline of the tuning benchmark (`ehopt.tuning.baseline`)."""

from __future__ import annotations

import math

import pytest

from ehopt.model.family import Smoothing
from ehopt.tuning.baseline import nelder_mead_to_target, penalised_objective
from ehopt.tuning.study_file import default_study

STUDY = default_study()
SMOOTH = Smoothing().scaled(STUDY.options.width_factors[-1])


def test_penalised_objective_is_the_worst_rise_plus_penalties():
    f = penalised_objective(STUDY.scenarios, STUDY.options, SMOOTH)
    # kp = kd = 3: no overshoot, above the stall bound, PM > 45 deg: no penalty
    value, worst, viol = f(3.0, 3.0)
    assert viol == 0.0 and value == worst
    assert worst == pytest.approx(0.1445, abs=2e-3)  # the exact 1 rad step rises in 0.1445 s
    # kd = 0: the P loop overshoots about 40 %: penalised
    value, worst, viol = f(3.0, 0.0)
    assert viol > 0.3 and value > worst + 1.0


def test_race_stops_at_the_first_feasible_point_within_the_target():
    f = penalised_objective(STUDY.scenarios, STUDY.options, SMOOTH)
    start = f(STUDY.options.kp_initial, STUDY.options.kd_initial)[1]
    race = nelder_mead_to_target(STUDY.scenarios, STUDY.options, start, smoothing=SMOOTH)
    assert race.reached and race.nfev_to_target == 1 and race.restarts == 1
    assert race.time_to_target_s is not None and race.max_rise_s <= start * (1 + 1e-3)


def test_race_reports_an_unreached_target_with_its_budget():
    # below the slew-rate bound no drive can rise that fast: the budget runs out
    race = nelder_mead_to_target(
        STUDY.scenarios, STUDY.options, 0.01, smoothing=SMOOTH, max_restarts=2, maxfev=25
    )
    assert not race.reached and race.nfev_to_target is None and race.time_to_target_s is None
    assert race.nfev == 25 and math.isfinite(race.max_rise_s) and race.max_rise_s > 0.1


@pytest.mark.parametrize("target", [0.0, -1.0, math.inf, math.nan])
def test_race_rejects_a_bad_target(target):
    with pytest.raises(ValueError, match="target_max_rise_s"):
        nelder_mead_to_target(STUDY.scenarios, STUDY.options, target, smoothing=SMOOTH)
