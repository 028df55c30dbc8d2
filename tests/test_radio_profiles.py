"""The radio profiles (onboard/data/channel_*.toml) and the emulated radio that plays them:
TDM windows, rate limits and size-dependent loss match each profile's analysis within 4 sigma.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from onboard.config.channels import load_channel
from onboard.units.delay import attempts_sf, bound_from_chain, retry_chain
from sim_bridge.radio.channel_sim import GilbertElliottLink

PROFILES = ("wifi_a2a", "sik433", "sik915", "espnow", "crazyradio")
DOC = Path(__file__).resolve().parents[1] / "docs" / "channel.md"
#: Packets far apart in time (30 s): the fading decorrelates (lambda^k ~ 0 after 2 s at any
#: speed >= 0.2 m/s), so they are independent draws of the stationary law and binomial
#: sigmas apply.
SPACING_S = 30.0
N_PACKETS = 3000
V_MPS = 1.0


def _loss_distance(p) -> float:
    """A distance where the profile loses 2-40 % of the packets (a measurable rate)."""
    for d in np.geomspace(2.0, 1e5, 300):
        if 0.02 <= bound_from_chain(retry_chain(float(d), V_MPS, p), p).p_loss <= 0.4:
            return float(d)
    raise AssertionError(f"{p.name}: no distance with a measurable loss")


@pytest.mark.parametrize("name", PROFILES)
def test_profile_loads_with_its_sources_documented(name):
    p = load_channel(name)
    assert p.name == name and p.source and p.description
    text = DOC.read_text(encoding="utf-8")
    assert f"channel_{name}.toml" in text, f"docs/channel.md does not document {name}"


def test_wifi_air_to_air_fails_around_75_m():
    p = load_channel("wifi_a2a")
    loss = {d: bound_from_chain(retry_chain(d, V_MPS, p), p).p_loss for d in (40.0, 75.0, 110.0)}
    # WFCS 2016: "ceases around 75 m": below 0.5 % at 40 m, percents at 75 m, ~10 % at 110 m.
    assert loss[40.0] < 5e-3 < loss[75.0] < 0.05 < loss[110.0]


@pytest.mark.parametrize("name", PROFILES)
def test_emulated_loss_matches_the_profile(name):
    p = load_channel(name)
    d = _loss_distance(p)
    sizes = (60, p.mtu_bytes) if p.bit_error_rate > 0.0 else (p.mtu_bytes,)
    for nbytes in sizes:
        link = GilbertElliottLink(p, np.random.default_rng(7), include_computation_delay=False)
        lost = sum(not link.transmit(SPACING_S * i, d, V_MPS, nbytes, i % 2).delivered
                   for i in range(N_PACKETS))
        e = p.size_loss(nbytes)
        expected = float(attempts_sf(p.retry_limit, retry_chain(d, V_MPS, p), e_g=e, e_b=1.0))
        sigma = math.sqrt(N_PACKETS * expected * (1.0 - expected))
        assert abs(lost - N_PACKETS * expected) <= 4.0 * sigma + 1.0, (name, nbytes, lost,
                                                                        expected)


def test_size_dependent_loss_grows_with_the_packet():
    p = load_channel("espnow")
    rates = []
    for nbytes in (20, 120, 250):
        link = GilbertElliottLink(p, np.random.default_rng(3), include_computation_delay=False)
        rates.append(sum(not link.transmit(SPACING_S * i, 50.0, V_MPS, nbytes).delivered
                         for i in range(2000)) / 2000)
    assert rates[0] < rates[1] < rates[2]
    assert rates[2] == pytest.approx(p.size_loss(250) ** p.retry_limit, abs=0.05)


@pytest.mark.parametrize("name", ["sik433", "espnow"])
def test_emulated_delay_matches_tdm_wait_and_airtime(name):
    """Mean one-way delay of packets sent at random times: TDM wait + retries + airtime."""
    p = load_channel(name)
    rng = np.random.default_rng(11)
    link = GilbertElliottLink(p, np.random.default_rng(5), include_computation_delay=False)
    d, nbytes = 30.0, p.mtu_bytes // 2
    delays = []
    for i in range(N_PACKETS):
        t = SPACING_S * i + float(rng.uniform(0.0, 2.0 * max(p.tdm_window_s, 1e-3)))
        dl = link.transmit(t, d, V_MPS, nbytes, 0)
        if dl.delivered:
            delays.append(dl.delay_s)
    a, w = p.airtime_s(nbytes), p.tdm_window_s
    # Sender 0 owns [0, W) of each 2W frame; a packet that does not fit waits for the next.
    wait = (w + a) ** 2 / (4.0 * w) if w > 0.0 else 0.0
    e = p.size_loss(nbytes)
    b = bound_from_chain(retry_chain(d, V_MPS, p), p, e_g=e, e_b=1.0)
    expected = wait + (b.tau_mean_s - p.tau_c_s - p.t_success_s) + a
    x = np.asarray(delays)
    assert abs(x.mean() - expected) <= 4.0 * x.std() / math.sqrt(len(x)), (x.mean(), expected)


def test_tdm_and_rate_limit_on_a_burst():
    """A burst of full packets: each starts in the sender's own window, fits in it, and the
    packets never overlap on the air (the rate limit): floor(W / airtime) per window."""
    p = load_channel("sik433")
    link = GilbertElliottLink(p, np.random.default_rng(1), include_computation_delay=False)
    a, w = p.airtime_s(p.mtu_bytes), p.tdm_window_s
    ends = []
    for sender in (0, 1):
        ends.append([link.transmit(0.0, 5.0, V_MPS, p.mtu_bytes, sender).delay_s
                     for _ in range(30)])
    for sender, e in enumerate(ends):
        starts = np.asarray(e) - a
        k = np.floor(starts / w + 1e-9)
        assert np.all((k - sender) % 2 == 0)  # own windows only
        assert np.all(starts + a <= (k + 1) * w + 1e-9)  # the packet fits its window
        assert np.all(np.diff(starts) >= a - 1e-12)  # one packet on the air at a time
        per_window = np.unique(k, return_counts=True)[1]
        assert per_window[:-1].tolist() == [int(w // a)] * (len(per_window) - 1)
    # Throughput of one direction: floor(W/a) packets per 2W frame, well below the air rate.
    span = max(ends[0])
    assert 30 * p.mtu_bytes * 8 / span <= p.air_rate_bps / 2


def test_unlimited_radios_keep_their_delays():
    """No air rate, no TDM: the delay is the ARQ delay exactly, as before the profiles."""
    p = load_channel()
    link = GilbertElliottLink(p, np.random.default_rng(2))
    for i in range(200):
        dl = link.transmit(0.01 * i, 100.0, 5.0, 1000, i % 2)
        assert dl.delay_s == (dl.attempts - 1) * p.retry_spacing_s + p.t_success_s + p.tau_c_s


def _five_segment_data() -> object:
    from onboard.link.messages import StandOnData, TrajectorySegment

    segs = tuple(TrajectorySegment(float(i), float(i + 1), np.zeros((10, 3)) + i)
                 for i in range(5))
    return StandOnData(1, 1, 0.0, [0, 0, 2], [1, 0, 0], [0, 0, 0], segs)


def test_a_message_over_the_radio_mtu_is_refused_in_the_open():
    """An S_S with five degree-9 segments does not fit SiK's 252-B packets: with
    fragmentation off the transport refuses it with a record and a counter, never hands it
    to the radio to be dropped (fragmentation: tests/test_fragments.py)."""
    from onboard.link.crypto import LinkKeys
    from onboard.link.messages import Codec
    from onboard.runtime.radio import RadioCore

    records: list[dict] = []
    codec = Codec(LinkKeys.from_psk(bytes(range(32)), 1, 2), session_id=1)
    mtu = load_channel("sik433").mtu_bytes
    core = RadioCore(codec, rng=np.random.default_rng(0), on_packet=records.append, mtu_bytes=mtu,
                     fragment=False)
    assert core.send(0.0, _five_segment_data(), reliable=True) == []
    assert core.stats().refused_mtu == 1
    (rec,) = records
    assert rec["outcome"] == "refused_mtu" and rec["nbytes"] > mtu and rec["delivered"] is False
    # Without the MTU (or with Wi-Fi's 1472 B) the same message goes out.
    wide = RadioCore(Codec(LinkKeys.from_psk(bytes(range(32)), 1, 2), session_id=1),
                     rng=np.random.default_rng(0),
                     mtu_bytes=load_channel("wifi_a2a").mtu_bytes)
    assert len(wide.send(0.0, _five_segment_data(), reliable=True)) == 1
