"""Benchmarks of the delay estimator D and the sampled channel.

Run: ``.venv/bin/python -m pytest benchmarks/bench_delay.py --benchmark-enable -q``
(CI does not run benchmarks). Figures are in docs/channel.md.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from onboard.config.channels import load_channel
from onboard.units.delay import DelayEstimator, tau_max
from sim_bridge.radio.channel_sim import GilbertElliottLink

PARAMS = load_channel()


@pytest.mark.parametrize("ge_model", ["exact", "lcr"])
def test_tau_max_recompute(benchmark, ge_model):
    p = PARAMS.replace(ge_model=ge_model)
    d = itertools.cycle(np.linspace(100.0, 500.0, 97).tolist())
    benchmark(lambda: tau_max(next(d), 5.0, p))


def test_estimate_inside_band(benchmark):
    """The common call: d_max inside the band, no recompute."""
    est = DelayEstimator(PARAMS)
    est.estimate(0.0, 300.0, 5.0)
    t = itertools.count()
    benchmark(lambda: est.estimate(next(t) * 1e-3, 301.0, 5.0))


def test_estimate_band_exit(benchmark):
    """Every call leaves the band (worst case: a recompute each time, exact chain)."""
    est = DelayEstimator(PARAMS)
    i = itertools.count()
    benchmark(lambda: est.estimate(next(i) * 1e-3, 100.0 + 25.0 * (next(i) % 16), 5.0))


@pytest.mark.parametrize("resolution_m", [0.5, 0.0])
def test_link_transmit(benchmark, resolution_m):
    """One packet at 400 m with the geometry changing 0.1 m per packet: the cached chain
    (default 0.5 m resolution) or a new exact chain every packet (0)."""
    link = GilbertElliottLink(PARAMS, np.random.default_rng(0),
                              distance_resolution_m=resolution_m)
    i = itertools.count()

    def send():
        k = next(i)
        return link.transmit(0.02 * k, 400.0 + 0.1 * (k % 200), 5.0)

    benchmark(send)
