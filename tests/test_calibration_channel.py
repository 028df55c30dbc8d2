"""Channel calibration recovers known parameters from synthetic traces; files and CLI work.

The traces come from generators written here, independent of the module under test
(``calibration.channel.synthetic_trace`` is not used): Rice fading as Clarke's
sum-of-sinusoids (random arrival angles, so the scattered part has Jakes' correlation
``J0(2 pi f_D tau)`` by construction rather than by an AR(1) recursion), the link budget
from the textbook log-distance law, and Gilbert's chain sampled directly.

Tolerances are 5 standard deviations of the estimate measured over 8 seeded repetitions of
the same experiment with these generators (numbers in the constants' comments), so each
single-seed test has a wide margin yet fails if the estimator is biased by more than that.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from calibration.channel import (
    TraceFormatError,
    TraceRecord,
    calibrate_channel,
    fit_ge_counting,
    fit_gilbert3,
    fit_link_budget,
    read_run_radio,
    read_trace,
    write_trace,
)
from onboard.config.channels import load_channel
from onboard.units.channel_model import ge_params, ge_params_exact
from sim_bridge.radio.channel_sim import GilbertElliottLink

BASE = load_channel()
TRUTH = BASE.replace(path_loss_exponent=2.3, path_loss_excess_db=4.0, rice_k_db=8.0)
SPEED_OF_LIGHT_MPS = 299_792_458.0

# Link budget, 5000 records at 30-450 m, 0.1 s apart (beyond the 25 ms coherence time at
# 5 m/s), with RSSI: sd over 8 seeds 0.012 (exponent), 0.25 dB (excess), 0.15 dB (K).
LINK_N = 5000
EXPONENT_TOL = 0.06
EXCESS_TOL_DB = 1.3
K_TOL_DB = 0.75
# K from losses only (path loss known), 5000 records at 200-600 m: sd 0.30 dB.
K_LOSS_ONLY_TOL_DB = 1.5
# Counting on a Rice-fading trace (1 ms records, 450 m, 5 m/s) vs the exact chain: 200 000
# records (200 s): relative sd over 8 seeds 3.0 % (p), 2.0 % (r), 3.8 % (loss rate), largest
# deviation 6.7 %: the fading is not Markov and its bursts are long-range correlated, so it
# needs long traces. 20 % is 5 sd of the loss rate.
FADING_N = 200_000
FADING_RTOL = 0.2
# Gilbert's three-parameter fit on a Gilbert chain (p 0.02, r 0.25, h 0.3), 100 000 records:
# sd 0.0004 (p), 0.0055 (r), 0.006 (h).
GILBERT_N = 100_000
GILBERT_TOL = {"p_gb": 0.002, "p_bg": 0.028, "h": 0.03}
MC_SIGMAS = 4.0


def _clarke_trace(params, d_m, v_rel_mps: float, dt_s: float, rng: np.random.Generator,
                  rssi: bool = True, paths: int = 64, block_s: float = 10.0) -> list:
    """Independent reference trace: Rice fading ``h = sqrt(K/(K+1)) + z/sqrt(K+1)`` with the
    scattered part ``z`` a sum of ``paths`` unit-power sinusoids at Doppler shifts
    ``f_D cos(alpha)`` (Clarke's model; angles and phases redrawn every ``block_s`` so long
    traces average over many geometries), delivered iff the received level ``P_t - PL(d) +
    20 log10 |h|`` reaches the sensitivity; RSSI = that level."""
    d = np.asarray(d_m, dtype=float)
    n = d.size
    k = 10.0 ** (params.rice_k_db / 10.0)
    f_d = v_rel_mps * params.carrier_hz / SPEED_OF_LIGHT_MPS
    t = np.arange(n) * dt_s
    z = np.empty(n, dtype=complex)
    per = max(1, round(block_s / dt_s))
    for i0 in range(0, n, per):
        alpha, phase = rng.uniform(0.0, 2 * np.pi, (2, paths))
        arg = 2 * np.pi * f_d * np.outer(t[i0:i0 + per], np.cos(alpha)) + phase
        z[i0:i0 + per] = np.exp(1j * arg).sum(axis=1) / math.sqrt(paths)
    h = math.sqrt(k / (k + 1.0)) + z / math.sqrt(k + 1.0)
    d0 = params.path_loss_ref_m
    loss_db = (20 * math.log10(4 * math.pi * d0 * params.carrier_hz / SPEED_OF_LIGHT_MPS)
               + params.path_loss_excess_db
               + 10 * params.path_loss_exponent * np.log10(np.maximum(d, d0) / d0))
    level = params.tx_power_dbm - loss_db + 20 * np.log10(np.abs(h))
    ok = level >= params.sensitivity_dbm
    return [TraceRecord(float(t[i]), float(d[i]), bool(ok[i]), None,
                        float(level[i]) if (rssi and ok[i]) else None) for i in range(n)]


def test_link_budget_recovered_with_rssi():
    rng = np.random.default_rng(0)
    tr = _clarke_trace(TRUTH, rng.uniform(30, 450, LINK_N), 5.0, 0.1, rng)
    fit = fit_link_budget(tr, BASE)
    assert fit.fitted == ("path_loss_exponent", "path_loss_excess_db", "rice_k_db")
    assert fit.path_loss_exponent == pytest.approx(2.3, abs=EXPONENT_TOL)
    assert fit.path_loss_excess_db == pytest.approx(4.0, abs=EXCESS_TOL_DB)
    assert fit.rice_k_db == pytest.approx(8.0, abs=K_TOL_DB)
    assert 0 < fit.n_lost < LINK_N and fit.n_rssi == LINK_N - fit.n_lost


def test_rice_k_from_losses_only():
    truth = BASE.replace(rice_k_db=6.0)
    rng = np.random.default_rng(1)
    tr = _clarke_trace(truth, rng.uniform(200, 600, LINK_N), 5.0, 0.1, rng, rssi=False)
    fit = fit_link_budget(tr, BASE)
    assert fit.fitted == ("rice_k_db",)
    assert fit.rice_k_db == pytest.approx(6.0, abs=K_LOSS_ONLY_TOL_DB)
    assert fit.path_loss_exponent == BASE.path_loss_exponent


def test_counting_on_fading_trace_recovers_the_exact_chain():
    rng = np.random.default_rng(2)
    tr = _clarke_trace(BASE, np.full(FADING_N, 450.0), 5.0, BASE.slot_s, rng, rssi=False)
    fit = fit_ge_counting([not r.delivered for r in tr])
    ref = ge_params_exact(450.0, 5.0, BASE)
    assert fit.p_gb == pytest.approx(ref.p_gb, rel=FADING_RTOL)
    assert fit.p_bg == pytest.approx(ref.p_bg, rel=FADING_RTOL)
    assert fit.loss_rate == pytest.approx(ref.pi_b, rel=FADING_RTOL)


def test_counting_on_a_markov_chain_is_binomially_exact():
    p = BASE.replace(retry_limit=1)
    link = GilbertElliottLink(p, np.random.default_rng(3))
    lost = [not link.transmit(i * p.slot_s, 500.0, 5.0).delivered for i in range(100_000)]
    fit = fit_ge_counting(lost)
    ref = ge_params(500.0, 5.0, p)
    # Given the number of pairs leaving a state, the exits are Binomial(n, p): 4 sigma.
    assert abs(fit.p_bg - ref.p_bg) < MC_SIGMAS * math.sqrt(ref.p_bg * (1 - ref.p_bg)
                                                             / fit.n_pairs_bad)
    assert abs(fit.p_gb - ref.p_gb) < MC_SIGMAS * math.sqrt(ref.p_gb * (1 - ref.p_gb)
                                                             / fit.n_pairs_good)
    # and Gilbert's fit of a pure GE chain finds h ~ 0 (no deliveries in Bad)
    g = fit_gilbert3(lost)
    assert g.h == pytest.approx(0.0, abs=0.03)
    assert g.p_bg == pytest.approx(fit.p_bg, rel=0.1)


def _gilbert_chain(p: float, r: float, h: float, n: int, rng: np.random.Generator) -> np.ndarray:
    """Independent sampler of Gilbert's model (Bad delivers with probability h)."""
    bad = rng.random() < p / (p + r)
    out = np.empty(n, dtype=bool)
    u, v = rng.random(n), rng.random(n)
    for i in range(n):
        out[i] = bad and v[i] >= h
        bad = bool(u[i] >= r) if bad else bool(u[i] < p)
    return out


def test_gilbert_three_parameter_fit_recovers_h():
    x = _gilbert_chain(0.02, 0.25, 0.3, GILBERT_N, np.random.default_rng(4))
    g = fit_gilbert3(x)
    assert g.p_gb == pytest.approx(0.02, abs=GILBERT_TOL["p_gb"])
    assert g.p_bg == pytest.approx(0.25, abs=GILBERT_TOL["p_bg"])
    assert g.h == pytest.approx(0.3, abs=GILBERT_TOL["h"])


def test_nothing_fitted_from_a_trace_without_losses_or_rssi():
    recs = [TraceRecord(0.1 * i, 50.0 + i, True) for i in range(200)]
    fit = fit_link_budget(recs, BASE)
    assert fit.fitted == ()
    assert (fit.path_loss_exponent, fit.rice_k_db) == (BASE.path_loss_exponent, BASE.rice_k_db)


def test_fits_refuse_degenerate_traces():
    with pytest.raises(ValueError, match="both are needed"):
        fit_ge_counting([False] * 100)
    with pytest.raises(ValueError, match="too few"):
        fit_gilbert3([False] * 50 + [True] + [False] * 50)
    with pytest.raises(ValueError, match="no records"):
        fit_link_budget([], BASE)


def test_transitions_not_counted_across_gaps():
    recs = [TraceRecord(float(i), 100.0, i % 2 == 0) for i in range(10)]  # alternating
    recs += [TraceRecord(1000.0 + i, 100.0, True) for i in range(10)]
    cal = calibrate_channel([recs], BASE)
    # 19 pairs overall but the gap 9 -> 1000 s is not a pair: 9 + 9 = 18
    assert cal.ge.n_pairs_good + cal.ge.n_pairs_bad == 18
    assert cal.record_spacing_s == 1.0


def test_trace_file_round_trip_and_errors(tmp_path):
    recs = [TraceRecord(0.0, 10.0, True, 0.004, -60.5), TraceRecord(0.1, 11.0, False)]
    f = tmp_path / "t.jsonl"
    write_trace(f, recs)
    assert read_trace(f) == recs
    f.write_text('{"t": 0, "d_m": 5, "delivered": true}\n\n# comment\n{"t": 1, "d_m": 5}\n')
    with pytest.raises(TraceFormatError, match=r"t.jsonl:4: field 'delivered'"):
        read_trace(f)
    f.write_text('{"t": 0, "d_m": -5, "delivered": true}\n')
    with pytest.raises(TraceFormatError, match="d_m"):
        read_trace(f)
    f.write_text('{"t": "now", "d_m": 5, "delivered": true}\n')
    with pytest.raises(TraceFormatError, match="'t'"):
        read_trace(f)
    f.write_text("not json\n")
    with pytest.raises(TraceFormatError, match="not JSON"):
        read_trace(f)


def test_run_folder_radio_topic(tmp_path):
    from onboard.logs.flightlog import RunLogger

    with RunLogger(tmp_path, "stand_on") as so, RunLogger(tmp_path, "give_way") as gw:
        for i in range(11):
            t = 0.1 * i
            so.state(t, [0.0, 0.0, 10.0], [0, 0, 0], [0, 0, 10.0], [0, 0, 0])
            gw.state(t, [100.0 + 10 * i, 0.0, 10.0], [100, 0, 0], [0, 0, 0], [0, 0, 0])
        gw.radio(0.25, "tx", "request", 1, 40, delivered=True)
        gw.radio(0.5, "tx", "request", 2, 40, delivered=False)
        gw.radio(0.55, "rx", "stand_on_data", 7, 200)  # rx: not a trace record
        so.radio(0.6, "tx", "stand_on_data", 3, 200, delivered=None)  # unknown: skipped
        so.radio(0.7, "tx", "stand_on_data", 4, 200, delivered=True, d_m=123.0)
    recs = read_run_radio(tmp_path)
    assert [(r.t, r.delivered) for r in recs] == [(0.25, True), (0.5, False), (0.7, True)]
    assert recs[0].d_m == pytest.approx(125.0)  # interpolated between the /state samples
    assert recs[1].d_m == pytest.approx(150.0)
    assert recs[2].d_m == 123.0


def test_cli_writes_a_channel_file_load_channel_reads(tmp_path):
    rng = np.random.default_rng(6)
    tr = _clarke_trace(TRUTH, rng.uniform(30, 450, 3000), 5.0, 0.1, rng)
    trace = tmp_path / "trace.jsonl"
    write_trace(trace, tr)
    out, report = tmp_path / "fitted.toml", tmp_path / "report.json"
    proc = subprocess.run(
        [sys.executable, "-m", "offboard.cli", "calibrate", "channel", str(trace), "--out",
         str(out), "--report", str(report)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "path loss exponent" in proc.stdout
    fitted = load_channel(out)
    assert fitted.name == "fitted"
    assert fitted.path_loss_exponent == pytest.approx(2.3, abs=2 * EXPONENT_TOL)
    assert fitted.tx_power_dbm == BASE.tx_power_dbm
    rep = json.loads(report.read_text())
    assert rep["link"]["n_records"] == 3000 and rep["bins"]


def test_cli_reports_bad_input(tmp_path):
    bad = tmp_path / "bad.jsonl"
    bad.write_text("{}\n")
    proc = subprocess.run(
        [sys.executable, "-m", "offboard.cli", "calibrate", "channel", str(bad), "--out",
         str(tmp_path / "x.toml")], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1 and "delivered" in proc.stderr
