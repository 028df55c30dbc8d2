"""Channel model: link budget, Rice statistics and the Gilbert-Elliott chains.

References are independent of the code under test: channel.md's worked example, scipy.stats'
Rice distribution, a scipy.integrate.dblquad slow reference of the exact integral, Monte Carlo
of the jointly Gaussian channel pair, numpy matrix powers.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import integrate, special, stats

from onboard.config.channels import CHANNEL_DIR, load_channel
from onboard.units.channel_model import (
    GilbertElliott,
    bad_to_good_joint,
    doppler_hz,
    fade_margin_db,
    ge_params_exact,
    ge_params_lcr,
    level_crossing_rate,
    marcum_q1,
    path_loss_db,
    pi_bad,
    rho_threshold,
)
from onboard.units.channel_params import ChannelParams, ChannelParamsError

# channel.md worked example (free space, Tx 16 dBm, sensitivity -82 dBm, K = 10 dB,
# v_rel 5 m/s, T = 1 ms): (d, F, pi_B, p_BG). Values are given to 1 decimal (F) and 2
# significant figures (pi_B, p_BG); the level-crossing form gives them.
WORKED_EXAMPLE = [(300.0, 8.4, 2.0e-3, 0.23), (400.0, 5.9, 1.2e-2, 0.19)]
F_TOL_DB = 0.05  # half a unit of the last printed digit
# 2 significant figures; the 300 m value 2.0e-3 is truncated (the formula gives 2.08e-3),
# so half a unit (2.5 %) is too tight: 5 % relative.
PI_B_RTOL = 0.05
P_BG_ATOL = 0.005  # half a unit of the second decimal

# Independent-implementation agreement (scipy.stats.rice, ncx2): double precision functions
# of different algorithms agree to ~1e-12 relative on these moderate arguments.
SCIPY_RTOL = 1e-9
# Quadrature of the exact integral against scipy.integrate.dblquad (epsrel 1e-10): the node
# counts in channel_model were chosen for 1e-6 over K 0-20 dB, F 0-20 dB, f_D T 1e-3-1.
QUAD_RTOL = 2e-6


def _params(**kw) -> ChannelParams:
    return ChannelParams().replace(**kw)


# --------------------------------------------------------------------------- link budget


def test_free_space_path_loss_at_2g4_is_40_05_plus_20_log_d():
    d = np.array([1.0, 10.0, 300.0, 1234.5])
    # channel.md: PL(d) = 40.05 + 20 log10(d) dB at 2.4 GHz, given to 0.01 dB.
    np.testing.assert_allclose(path_loss_db(d, ChannelParams()), 40.05 + 20 * np.log10(d),
                               atol=0.005)


def test_log_distance_exponent_and_excess():
    p = _params(path_loss_exponent=2.5, path_loss_ref_m=10.0, path_loss_excess_db=3.0)
    pl10 = path_loss_db(10.0, p)
    assert pl10 == pytest.approx(float(path_loss_db(10.0, ChannelParams())) + 3.0)
    assert path_loss_db(1000.0, p) - pl10 == pytest.approx(25.0 * 2.0)
    # held at d0 below the reference distance
    assert path_loss_db(2.0, p) == pytest.approx(pl10)


def test_scalar_and_array_paths_agree():
    p = ChannelParams()
    d = [5.0, 50.0, 500.0]
    np.testing.assert_allclose(fade_margin_db(np.array(d), p), [fade_margin_db(x, p) for x in d],
                               rtol=1e-14)
    np.testing.assert_allclose(pi_bad(p.rice_k, np.array([0.2, 0.5])),
                               [pi_bad(p.rice_k, 0.2), pi_bad(p.rice_k, 0.5)], rtol=1e-14)


def test_doppler_is_about_8_hz_per_mps_at_2g4():
    assert doppler_hz(5.0, 2.4e9) == pytest.approx(5.0 / 0.12491, rel=1e-4)
    with pytest.raises(ValueError, match="v_rel_mps"):
        doppler_hz(-1.0, 2.4e9)


@pytest.mark.parametrize("bad", [-1.0, math.nan, math.inf])
def test_bad_distance_rejected(bad):
    with pytest.raises(ValueError, match="d_m"):
        path_loss_db(bad, ChannelParams())


# --------------------------------------------------------------------------- worked example


@pytest.mark.parametrize(("d", "f_db", "pi_b", "p_bg"), WORKED_EXAMPLE)
def test_worked_example_of_channel_md(d, f_db, pi_b, p_bg):
    p = _params(ge_model="lcr")
    assert fade_margin_db(d, p) == pytest.approx(f_db, abs=F_TOL_DB)
    ge = ge_params_lcr(d, 5.0, p)
    assert ge.pi_b == pytest.approx(pi_b, rel=PI_B_RTOL)
    assert ge.p_bg == pytest.approx(p_bg, abs=P_BG_ATOL)


# --------------------------------------------------------------------------- Rice statistics


@pytest.mark.parametrize("k_db", [-40.0, 0.0, 10.0, 20.0])
@pytest.mark.parametrize("rho", [0.05, 0.3, 0.8, 1.5])
def test_pi_bad_is_the_rice_cdf(k_db, rho):
    k = 10 ** (k_db / 10)
    # scipy.stats.rice: envelope with LOS amplitude nu and scatter sigma per dimension,
    # b = nu / sigma; here E|h|^2 = nu^2 + 2 sigma^2 = 1.
    sigma = math.sqrt(1.0 / (2.0 * (k + 1.0)))
    ref = stats.rice.cdf(rho, b=math.sqrt(2.0 * k), scale=sigma)
    assert pi_bad(k, rho) == pytest.approx(ref, rel=SCIPY_RTOL)
    a, b = math.sqrt(2 * k), rho * math.sqrt(2 * (k + 1))
    assert marcum_q1(a, b) == pytest.approx(stats.ncx2.sf(b * b, 2, a * a), rel=SCIPY_RTOL)


def test_pi_bad_monte_carlo():
    rng = np.random.default_rng(11)
    n = 2_000_000
    k, rho = 10.0, 0.5
    mu, s = math.sqrt(k / (k + 1)), math.sqrt(1 / (2 * (k + 1)))
    h = mu + s * (rng.standard_normal(n) + 1j * rng.standard_normal(n))
    est = np.mean(np.abs(h) < rho)
    p = pi_bad(k, rho)
    assert abs(est - p) < 4.0 * math.sqrt(p * (1 - p) / n)  # 4 sigma binomial


def test_rayleigh_limits():
    # K = 0: pi_B = 1 - exp(-rho^2), N_R = sqrt(2 pi) f_D rho exp(-rho^2) (Jakes).
    rho, f_d = 0.4, 30.0
    assert pi_bad(0.0, rho) == pytest.approx(1 - math.exp(-rho * rho), rel=SCIPY_RTOL)
    assert level_crossing_rate(0.0, rho, f_d) == pytest.approx(
        math.sqrt(2 * math.pi) * f_d * rho * math.exp(-rho * rho), rel=1e-12)


def test_lcr_large_k_does_not_overflow():
    n_r = level_crossing_rate(10.0**4, 0.99, 40.0)
    assert math.isfinite(n_r) and n_r > 0.0


def test_rho_threshold():
    assert rho_threshold(20.0) == pytest.approx(0.1)
    np.testing.assert_allclose(rho_threshold(np.array([0.0, 6.0])), [1.0, 10 ** (-0.3)])


# --------------------------------------------------------------------------- exact chain


def _dblquad_joint(k: float, rho: float, rc: float) -> float:
    """Slow reference: adaptive 2-D quadrature of the same integral."""
    s2 = 1 / (k + 1)
    mu = math.sqrt(k * s2)
    c2 = (1 - rc * rc) * s2

    def f(th, r):
        d1 = r * r + mu * mu - 2 * r * mu * math.cos(th)
        re, im = mu + rc * (r * math.cos(th) - mu), rc * r * math.sin(th)
        q1 = 1 - special.chndtr(2 * rho * rho / c2, 2, 2 * (re * re + im * im) / c2)
        return 2 * math.exp(-d1 / s2) / (math.pi * s2) * q1 * r

    return integrate.dblquad(f, 0, rho, 0, math.pi, epsabs=0, epsrel=1e-10)[0]


# dblquad reports that roundoff limits it near epsrel 1e-10; still far below QUAD_RTOL.
@pytest.mark.filterwarnings("ignore::scipy.integrate.IntegrationWarning")
@pytest.mark.parametrize(
    ("k_db", "f_db", "fdt"),
    [(0, 3, 0.001), (10, 8.4, 0.04), (10, 0, 1.0), (5, 0, 1.0), (15, 6, 0.01), (20, 3, 0.1),
     (10, 10, 0.4)],
)
def test_exact_quadrature_matches_adaptive_reference(k_db, f_db, fdt):
    k, rho = 10 ** (k_db / 10), 10 ** (-f_db / 20)
    rc = float(special.j0(2 * math.pi * fdt))
    assert bad_to_good_joint(k, rho, rc) == pytest.approx(_dblquad_joint(k, rho, rc),
                                                          rel=QUAD_RTOL)


@pytest.mark.parametrize(("k", "rho", "fdt"), [(10.0, 0.38, 0.04), (1.0, 0.56, 0.1),
                                                (10.0, 0.5, 0.16)])
def test_exact_joint_against_monte_carlo_of_gaussian_pair(k, rho, fdt):
    rng = np.random.default_rng(5)
    n = 2_000_000
    rc = float(special.j0(2 * math.pi * fdt))
    s = math.sqrt(1 / (2 * (k + 1)))
    mu = math.sqrt(k / (k + 1))
    z1 = s * (rng.standard_normal(n) + 1j * rng.standard_normal(n))
    z3 = s * (rng.standard_normal(n) + 1j * rng.standard_normal(n))
    h1, h2 = mu + z1, mu + rc * z1 + math.sqrt(1 - rc * rc) * z3
    est = np.mean((np.abs(h1) < rho) & (np.abs(h2) >= rho))
    p = bad_to_good_joint(k, rho, rc)
    assert abs(est - p) < 4.0 * math.sqrt(p * (1 - p) / n)


def test_exact_and_lcr_agree_in_the_slow_fading_limit():
    # As f_D T -> 0 the joint mass is N_R T (one crossing per slot): two derivations meet.
    p = ChannelParams()
    for d in (200.0, 300.0, 450.0):
        a, b = ge_params_lcr(d, 0.5, p), ge_params_exact(d, 0.5, p)  # f_D T = 0.004
        assert b.pi_b == pytest.approx(a.pi_b, rel=1e-14)
        assert b.p_bg == pytest.approx(a.p_bg, rel=1e-3)


def _lcr_over_exact_reference(k: float, rho: float, fdt: float) -> float:
    """Independent ``p_BG(lcr) / p_BG(exact)``: Stüber's Rice level-crossing rate with
    scipy's ``iv`` (times T, clipped to a probability as a p_BG must be) over the dblquad
    joint mass, both divided by scipy.stats.rice's ``pi_B``."""
    s = math.sqrt(1 / (2 * (k + 1)))
    pi_b = stats.rice.cdf(rho / s, math.sqrt(k / (k + 1)) / s)
    n_r_t = (math.sqrt(2 * math.pi * (k + 1)) * fdt * rho * math.exp(-k - (k + 1) * rho * rho)
             * special.iv(0, 2 * rho * math.sqrt(k * (k + 1))))
    joint = _dblquad_joint(k, rho, float(special.j0(2 * math.pi * fdt)))
    return min(1.0, n_r_t / pi_b) / (joint / pi_b)


# The implementation's ratio against the reference: the joint masses agree to QUAD_RTOL
# (2e-6); measured agreement 6e-9 relative. 1e-5 = 5x QUAD_RTOL.
LCR_RATIO_RTOL = 1e-5
# docs/channel.md's table of the ratio at 300 m, T = 1 ms, printed to 3 decimals:
# (K dB, f_D T, printed value), checked against the reference to half a unit.
LCR_TABLE = [(10, 0.02, 1.003), (10, 0.08, 1.054), (10, 0.16, 1.220), (15, 0.02, 1.009),
             (15, 0.08, 1.141), (15, 0.16, 1.059)]
PRINTED_ATOL = 0.0005


# dblquad reports that roundoff limits it near epsrel 1e-10; still far below QUAD_RTOL.
@pytest.mark.filterwarnings("ignore::scipy.integrate.IntegrationWarning")
def test_where_the_level_crossing_approximation_breaks():
    """LCR vs exact over f_D T at 300 m (F = 8.4 dB at K = 10 dB), against an independent
    reference (:func:`_lcr_over_exact_reference`) rather than the implementation's own
    ratios: docs/channel.md's table and its claims (within 1 % at 0.02, 3-8 % at 0.08 and
    beyond 15 % at 0.16 for K = 10 dB; "10-20 % at 0.08" is the K = 15 dB row)."""
    base = _params(slot_s=1e-3)
    ref = {}
    for k_db, fdt, printed in LCR_TABLE:
        p = base.replace(rice_k_db=float(k_db))
        k, rho = p.rice_k, rho_threshold(float(fade_margin_db(300.0, p)))
        ref[k_db, fdt] = _lcr_over_exact_reference(k, rho, fdt)
        v = fdt * p.wavelength_m / p.slot_s
        impl = ge_params_lcr(300.0, v, p).p_bg / ge_params_exact(300.0, v, p).p_bg
        assert impl == pytest.approx(ref[k_db, fdt], rel=LCR_RATIO_RTOL), (k_db, fdt)
        assert ref[k_db, fdt] == pytest.approx(printed, abs=PRINTED_ATOL), (k_db, fdt)
    assert ref[10, 0.02] < 1.01
    assert 1.03 < ref[10, 0.08] < 1.08
    assert ref[10, 0.16] > 1.15
    assert 1.10 < ref[15, 0.08] < 1.20
    p = base
    lam = p.wavelength_m
    k, rho = p.rice_k, rho_threshold(float(fade_margin_db(300.0, p)))
    raw = level_crossing_rate(k, rho, 0.4 / p.slot_s) * p.slot_s / pi_bad(k, rho)
    assert raw > 1.0  # not a probability: the approximation has broken down
    assert ge_params_lcr(300.0, 0.4 * lam / p.slot_s, p).p_bg == 1.0  # clipped
    exact = ge_params_exact(300.0, 0.4 * lam / p.slot_s, p)
    assert exact.p_bg < 1.0


def test_frozen_channel_has_no_transitions():
    p = _params(v_rel_floor_mps=0.0)
    ge = ge_params_exact(400.0, 0.0, p)
    assert ge.p_gb == 0.0 and ge.p_bg == 0.0 and ge.pi_b > 0.0


# --------------------------------------------------------------------------- GE chain


@pytest.mark.parametrize("k", [0, 1, 2, 5, 17])
def test_advanced_is_the_matrix_power(k):
    ge = GilbertElliott.from_pi_b(0.1, 0.3)
    pk = np.linalg.matrix_power(ge.matrix(), k)
    np.testing.assert_allclose(ge.advanced(k).matrix(), pk, atol=1e-14)
    assert ge.advanced(k).pi_b == pytest.approx(0.1, rel=1e-12)


def test_advanced_real_steps_compose():
    # P^2.5 P^1.5 = P^4 (a sampled continuous-time chain; needs lambda >= 0).
    ge = GilbertElliott.from_pi_b(0.02, 0.2)
    np.testing.assert_allclose(ge.advanced(2.5).matrix() @ ge.advanced(1.5).matrix(),
                               ge.advanced(4).matrix(), atol=1e-14)


def test_from_pi_b_clips_and_keeps_pi_b():
    ge = GilbertElliott.from_pi_b(0.7, 0.9)  # p = 2.1 would not be a probability
    assert ge.p_gb == 1.0 and ge.pi_b == pytest.approx(0.7)


def test_inconsistent_chain_rejected():
    with pytest.raises(ValueError, match="pi_b"):
        GilbertElliott(0.1, 0.1, 0.2)
    with pytest.raises(ValueError, match="p_gb"):
        GilbertElliott(1.5, 0.1, 0.9)


# --------------------------------------------------------------------------- channel files


def test_default_file_equals_dataclass_defaults():
    p = load_channel()
    assert p == load_channel("default") == load_channel(CHANNEL_DIR / "channel_default.toml")
    assert p.replace(description="", source="") == ChannelParams()


def test_toml_round_trip(tmp_path):
    p = _params(rice_k_db=7.5, retry_limit=4, name="x", description='with "quotes"\nand lines')
    f = tmp_path / "c.toml"
    f.write_text(p.to_toml())
    assert load_channel(f) == p


@pytest.mark.parametrize(
    ("text", "field"),
    [
        ("rice_k_db = 100.0", "rice_k_db"),
        ("slot_s = -1.0", "slot_s"),
        ("tx_power_dbm = 'loud'", "tx_power_dbm"),
        ("retry_limit = 2.5", "retry_limit"),
        ("retry_limit = true", "retry_limit"),
        ("epsilon = 0.9", "epsilon"),
        ("ge_model = 'magic'", "ge_model"),
        ("rice_k = 10.0", "rice_k"),  # unknown (a typo of rice_k_db)
        ("retry_spacing_s = 0.0001", "retry_spacing_s"),  # below slot_s
        ("t_timeout_s = 0.0001", "t_timeout_s"),  # below t_success_s
        ("rates_bps = [6e6, 6e6]\nrate_sensitivities_dbm = [-82.0, -81.0]", "rates_bps"),
        ("rate_sensitivities_dbm = [-82.0]", "rate_sensitivities_dbm"),
        ("format_version = 2", "format_version"),
        ("tx_power_dbm = = 3", "<file>"),
    ],
)
def test_bad_channel_file_rejected_naming_the_field(tmp_path, text, field):
    f = tmp_path / "bad.toml"
    f.write_text(text + "\n")
    with pytest.raises(ChannelParamsError) as exc:
        load_channel(f)
    assert exc.value.field == field
    assert str(f) in str(exc.value) and field in str(exc.value)


def test_replace_validates():
    with pytest.raises(ChannelParamsError, match="epsilon"):
        ChannelParams().replace(epsilon=0.0)
    with pytest.raises(ChannelParamsError, match="nonsense"):
        ChannelParams().replace(nonsense=1)


def test_missing_file():
    with pytest.raises(FileNotFoundError):
        load_channel("no_such_channel")
