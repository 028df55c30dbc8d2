"""``giveway calibrate tracking``: a declared bound from run folders (issue 12, item 2)."""

from __future__ import annotations

import shutil
import tomllib

import numpy as np
import pytest
from scipy.stats import binom

from calibration.tracking import (
    fit_max_bound,
    fit_tracking_bound,
    min_windows,
    window_maxima,
    write_bound,
)
from offboard.cli import main
from onboard.config.vehicles import VEHICLE_DIR, load_vehicle


def test_order_statistic_bound_covers_the_quantile_at_the_stated_confidence():
    # Distribution-free: over many draws of 100 exponential samples, the bound lies above
    # the true 0.9 quantile in at least the stated 90 % of the draws (binomial sampling
    # error of 2000 draws: +-1.4 % at 2 sigma, so 0.88 cannot fail by chance).
    rng = np.random.default_rng(5)
    q_true = -np.log(1.0 - 0.9)
    covered = [fit_tracking_bound(rng.exponential(size=100), 0.9, 0.9).bound_m >= q_true
               for _ in range(2000)]
    assert np.mean(covered) >= 0.88
    fit = fit_tracking_bound(np.arange(1.0, 101.0), 0.9, 0.9)
    # smallest k with P(Bin(100, 0.9) <= k - 1) >= 0.9, computed here independently
    k = next(k for k in range(1, 101) if binom.cdf(k - 1, 100, 0.9) >= 0.9)
    assert (fit.order, fit.bound_m) == (k, float(k))


def test_too_few_windows_is_a_clear_error():
    assert min_windows(0.95, 0.95) == 59
    with pytest.raises(ValueError, match="needs at least 59"):
        fit_tracking_bound(np.ones(58), 0.95, 0.95)


def test_max_bound_covers_a_whole_missions_maximum_at_the_stated_confidence():
    # 119 sampled windows bound a 60-s mission (12 windows of 5 s) at 0.9: over many draws
    # the largest of a fresh mission's 12 windows stays within the bound in at least 90 % of
    # them (margin 1: the distribution-free part alone, 1 - 12/120; 2000 draws give +-1.3 %
    # at 2 sigma, so 0.88 cannot fail by chance). The same sample's 0.95 quantile bound,
    # what was declared before, covers a mission's maximum less often than it says.
    rng = np.random.default_rng(11)
    covered, covered_q = [], []
    for _ in range(2000):
        sample = rng.weibull(1.5, size=119)
        mission = rng.weibull(1.5, size=12).max()
        covered.append(mission <= fit_max_bound(sample, 0.9, 5.0, 60.0, margin=1.0).bound_m)
        covered_q.append(mission <= fit_tracking_bound(sample, 0.95, 0.95).bound_m)
    assert np.mean(covered) >= 0.88
    assert np.mean(covered_q) < 0.87  # measured 0.84
    fit = fit_max_bound(sample, 0.9, 5.0, 60.0)
    assert fit.windows_per_mission == 12 and fit.n_windows == 119
    assert fit.bound_m == max(1.25 * sample.max(), fit.gumbel_m)


def test_max_bound_refuses_too_few_windows_and_bad_settings():
    # n >= m / (1 - c) - 1: 12 windows at 0.9 need 119, at 0.95 239
    with pytest.raises(ValueError, match="needs at least 119"):
        fit_max_bound(np.ones(118), 0.9, 5.0, 60.0)
    with pytest.raises(ValueError, match="needs at least 239"):
        fit_max_bound(np.ones(200), 0.95, 5.0, 60.0)
    with pytest.raises(ValueError, match="--margin"):
        fit_max_bound(np.ones(200), 0.9, 5.0, 60.0, margin=0.5)


def test_a_max_bound_is_written_with_its_rule(tmp_path):
    vehicle = tmp_path / "v.toml"
    shutil.copy(VEHICLE_DIR / "crazyflie.toml", vehicle)
    fit = fit_max_bound(np.linspace(0.05, 0.2, 120), 0.9, 5.0, 60.0)
    write_bound(vehicle, fit, "runs A, B")
    assert load_vehicle(vehicle).tracking_bound_m == pytest.approx(
        np.ceil(fit.bound_m * 100 - 1e-9) / 100)
    assert "maximum of a 60-s mission at 0.9 confidence" in vehicle.read_text()


def test_window_maxima_drop_the_partial_window_and_flagged_ones():
    t = np.arange(0.0, 10.5, 0.5)
    e = np.where(t == 7.0, 3.0, 0.1)
    x, dropped = window_maxima(t, e, 5.0)
    np.testing.assert_array_equal(x, [0.1, 3.0])
    # a flagged step (an infeasible reference) at 7 s takes its window out, and is counted
    x, dropped = window_maxima(t, e, 5.0, flagged_t_s=np.array([7.0]))
    np.testing.assert_array_equal(x, [0.1])
    assert dropped == 1


@pytest.mark.slow
def test_calibrate_tracking_on_lockstep_runs_and_write_the_vehicle(tmp_path, capsys):
    runs = []
    for seed in (1, 2):
        out = tmp_path / f"run{seed}"
        main(["sim", "relay", "--out", str(out), "--seed", str(seed),
              "--vehicle-model", "kinematic"])
        runs.append(str(out))
    capsys.readouterr()
    vehicle = tmp_path / "v.toml"
    shutil.copy(VEHICLE_DIR / "crazyflie.toml", vehicle)
    code = main(["calibrate", "tracking", *runs, "--window-s", "2", "--write", str(vehicle)])
    printed = capsys.readouterr().out
    assert code == 0, printed
    # 2 runs x 2 agents x 30 windows of 2 s; the kinematic error stays within its share of
    # the declared bound the runs flew with (sim_bridge.lockstep.KINEMATIC_ERROR_SHARE).
    assert "of 120)" in printed
    fitted = load_vehicle(vehicle).tracking_bound_m
    assert 0.0 < fitted <= load_vehicle("px4_sih_quad").tracking_bound_m
    assert "giveway calibrate tracking" in vehicle.read_text()
    assert tomllib.loads(vehicle.read_text())["vehicle"]["mass_kg"] == 0.03  # rest kept
