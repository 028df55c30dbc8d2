"""The sampled radio link: one Gilbert-Elliott channel shared by the lockstep simulator and the
UDP radio emulator, so both see the statistics the delay estimator assumes.

A link keeps its Markov state (Good/Bad) between packets. At each packet the state is advanced
over the elapsed time, ``k = (t - t_state) / T`` slots, with the chain of the *current*
distance and relative speed (``P^k``, :meth:`onboard.units.channel_model.GilbertElliott.advanced`);
then the packet makes up to ``M`` attempts ``Delta`` apart, the chain advancing ``Delta / T``
slots between them, exactly the chain :func:`onboard.units.delay.retry_chain` analyses. An attempt
is
lost in Bad and gets through in Good (threshold model). The delivery delay is

    ``(N - 1) Delta + T_succ [+ tau_c] [+ extra_delay_s]``

so that the share of deliveries later than :func:`onboard.units.delay.tau_max` is at most
``epsilon`` (``tests/test_channel_sim.py``). ``tau_c`` is added by default because the lockstep
simulator computes in zero simulated time; the emulator, where computation takes real time,
turns it off.

Scenario studies ("growing losses, bursty") add a second, time-free burst process per attempt
(:class:`LossOverride`): extra losses with stationary probability ``p_loss`` in bursts of mean
``mean_burst_len`` attempts, on top of the physical channel or replacing it.

Reciprocity: fading is the same both ways on one frequency, so one link instance may serve
both directions of a pair of radios. The channel is *one* process in time: every attempt
samples it at its own time, conditioned on the nearest attempt already sampled (before or
after it: a stationary two-state chain is reversible, so stepping back in time uses the same
``P^k``). Overlapping transmissions therefore share fades: a packet sent while an earlier one
is still retrying through a Bad spell meets that spell too, instead of the earlier packet's
(future, usually Good) end state. Queueing is the transport's business, not the channel's.
Deterministic by seed: all randomness comes from
the ``numpy.random.Generator`` given.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

import numpy as np

from onboard.units.channel_model import GilbertElliott, ge_params
from onboard.units.channel_params import ChannelParams

__all__ = ["Delivery", "GilbertElliottLink", "LinkState", "LossOverride", "air_start_s",
           "transmit"]


@dataclass(frozen=True, slots=True)
class LossOverride:
    """An extra bursty loss process per attempt (scenario studies of losses up to 50 %).

    Attributes
    ----------
    p_loss : float
        Stationary probability that the process loses an attempt, in [0, 1).
    mean_burst_len : float
        Mean number of consecutive attempts it loses, ``>= 1``; ``1 / (1 - p_loss)`` means
        independent losses. Must be at least ``p_loss / (1 - p_loss)`` (a chain exists).
    replace : bool
        True: only this process loses attempts (the physical channel is ignored); False:
        an attempt is lost if either loses it.
    """

    p_loss: float
    mean_burst_len: float
    replace: bool = False

    def __post_init__(self) -> None:
        if not (math.isfinite(self.p_loss) and 0.0 <= self.p_loss < 1.0):
            raise ValueError(f"LossOverride.p_loss must be in [0, 1), got {self.p_loss!r}")
        if not (math.isfinite(self.mean_burst_len) and self.mean_burst_len >= 1.0):
            raise ValueError(
                f"LossOverride.mean_burst_len must be >= 1 attempt, got {self.mean_burst_len!r}"
            )
        if self.p_loss / (1.0 - self.p_loss) > self.mean_burst_len:
            raise ValueError(
                f"LossOverride.mean_burst_len must be >= p_loss / (1 - p_loss) = "
                f"{self.p_loss / (1.0 - self.p_loss):g} for p_loss={self.p_loss!r}, got "
                f"{self.mean_burst_len!r}"
            )

    @property
    def chain(self) -> GilbertElliott:
        """The per-attempt chain: ``pi_B = p_loss``, ``r = 1 / mean_burst_len``."""
        return GilbertElliott.from_pi_b(self.p_loss, 1.0 / self.mean_burst_len)


@dataclass(frozen=True, slots=True)
class Delivery:
    """Outcome of one packet.

    Attributes
    ----------
    delivered : bool
        Whether an attempt got through within the retry limit.
    delay_s : float
        Send to delivery [s]; ``inf`` when lost.
    attempts : int
        Attempts made, ``1..M`` (``M`` when lost).
    """

    delivered: bool
    delay_s: float
    attempts: int


@dataclass(frozen=True, slots=True)
class LinkState:
    """Channel state between packets.

    Attributes
    ----------
    samples : tuple of (float, bool)
        Recent physical samples ``(t_attempt_s, bad)`` sorted by time, so that a later packet
        whose attempts fall among them is conditioned on the nearest one. Kept to
        :data:`HISTORY_SAMPLES` entries within :data:`HISTORY_S` of the latest. Empty before
        the first packet.
    override_bad : bool
        The extra loss process (if any) in its losing state.
    busy_until_s : (float, float)
        When each of the two radios' transmitters is free again [s] (rate-limited radios
        queue packets behind each other).
    """

    samples: tuple[tuple[float, bool], ...] = ()
    override_bad: bool = False
    busy_until_s: tuple[float, float] = (-math.inf, -math.inf)

    @property
    def t_s(self) -> float | None:
        """Time of the latest attempt sampled [s]; None before the first packet."""
        return self.samples[-1][0] if self.samples else None

    @property
    def bad(self) -> bool:
        """Physical channel in Bad (envelope below threshold) at :attr:`t_s`."""
        return self.samples[-1][1] if self.samples else False


HISTORY_SAMPLES = 64
"""Samples kept: more than the attempts of several overlapping packets (retry limit <= 16)."""
HISTORY_S = 2.0
"""Seconds of history kept: far beyond the coherence time (0.2-0.4 / f_D, < 0.1 s above 1 m/s),
after which a sample carries no information about the state (``lambda^k`` ~ 0)."""


def _step(bad: bool, ge: GilbertElliott, u: float) -> bool:
    """One transition of ``ge`` from ``bad`` with the uniform draw ``u``."""
    return u >= ge.p_bg if bad else u < ge.p_gb


def _sample(
    samples: list[tuple[float, bool]], t: float, ge: GilbertElliott, slot_s: float, u: float
) -> bool:
    """The physical state at ``t`` given the nearest sample in time (stationary draw if none)."""
    if not samples:
        return u < ge.pi_b
    i = bisect.bisect_left(samples, (t, False))
    near = [samples[j] for j in (i - 1, i) if 0 <= j < len(samples)]
    t_near, bad_near = min(near, key=lambda x: abs(x[0] - t))
    return _step(bad_near, ge.advanced(abs(t - t_near) / slot_s), u)


def air_start_s(t: float, busy_until_s: float, airtime_s: float, sender: int,
                params: ChannelParams) -> float:
    """When a packet queued at ``t`` starts on the air [s].

    Behind the sender's previous packet (``busy_until_s``); with TDM (``tdm_window_s`` = W)
    only inside the sender's own windows ``[(2k + sender) W, (2k + sender + 1) W)``, and
    only if the whole packet fits in what is left of the window (else the next own window),
    as the SiK firmware does. A packet longer than a window starts at a window's start.
    """
    t0 = max(t, busy_until_s)
    w = params.tdm_window_s
    if w <= 0.0:
        return t0
    k = math.floor(t0 / w)
    if (k - sender) % 2 == 0 and t0 + airtime_s <= (k + 1) * w + 1e-12:
        return t0
    k_own = k + 1 if (k + 1 - sender) % 2 == 0 else k + 2
    return k_own * w


def transmit(
    state: LinkState,
    t: float,
    ge_slot: GilbertElliott,
    params: ChannelParams,
    rng: np.random.Generator,
    override: LossOverride | None = None,
    extra_delay_s: float = 0.0,
    include_computation_delay: bool = True,
    nbytes: int = 0,
    sender: int = 0,
) -> tuple[LinkState, Delivery]:
    """Send one packet at ``t`` over a channel whose per-slot chain is ``ge_slot`` (pure core).

    With a rate-limited radio (``air_rate_bps``) the packet first waits for the sender's
    transmitter and its TDM window (:func:`air_start_s`) and is on the air for
    ``8 nbytes / air_rate_bps``; every attempt is also lost to bit errors with
    ``params.size_loss(nbytes)`` (``bit_error_rate``), independently of the fading.

    Parameters
    ----------
    state : LinkState
    t : float
        Send time [s].
    ge_slot : GilbertElliott
        Per-slot chain of the present geometry (:func:`onboard.units.channel_model.ge_params`).
    params : ChannelParams
        ARQ timing (``slot_s``, ``retry_limit``, ``retry_spacing_s``, ``t_success_s``,
        ``tau_c_s``).
    rng : numpy.random.Generator
        The only source of randomness.
    override : LossOverride, optional
    extra_delay_s : float
        Constant latency added to every delivery [s].
    include_computation_delay : bool
        Add ``tau_c`` to the delay (lockstep: yes; emulator with real computation: no).
    nbytes : int
        Size of the packet [B] (airtime and bit-error loss).
    sender : int
        Which of the two radios sends (0 or 1): its transmitter queue and TDM window.

    Returns
    -------
    (LinkState, Delivery)
    """
    if not math.isfinite(t):
        raise ValueError(f"t must be a finite time in s, got {t!r}")
    if not (math.isfinite(extra_delay_s) and extra_delay_s >= 0.0):
        raise ValueError(f"extra_delay_s must be >= 0 s, got {extra_delay_s!r}")
    if sender not in (0, 1):
        raise ValueError(f"sender must be 0 or 1, got {sender!r}")
    ov_chain = override.chain if override is not None else None
    airtime = params.airtime_s(nbytes)
    size_loss = params.size_loss(nbytes) if params.bit_error_rate > 0.0 else 0.0
    t_air = air_start_s(t, state.busy_until_s[sender], airtime, sender, params)
    samples = list(state.samples)
    ov_bad = state.override_bad
    physical = override is None or not override.replace
    attempts = 0
    delivered = False
    t_attempt = t
    bad = False
    for attempts in range(1, params.retry_limit + 1):
        t_attempt = t_air + (attempts - 1) * params.retry_spacing_s
        bad = _sample(samples, t_attempt, ge_slot, params.slot_s, rng.random())
        # Bit errors (independent of the fade; no draw without them, so runs without
        # bit errors keep their random streams).
        bit_lost = size_loss > 0.0 and rng.random() < size_loss
        bisect.insort(samples, (t_attempt, bad))
        if ov_chain is not None:
            # The override is time-free: one step per attempt (a burst is counted in attempts).
            ov_bad = (rng.random() < ov_chain.pi_b if state.t_s is None and attempts == 1
                      else _step(ov_bad, ov_chain, rng.random()))
        if not ((physical and bad) or ov_bad or bit_lost):
            delivered = True
            break
    latest_t = samples[-1][0]
    kept = tuple(x for x in samples[-HISTORY_SAMPLES:] if x[0] >= latest_t - HISTORY_S)
    busy = list(state.busy_until_s)
    if params.air_rate_bps > 0.0:
        busy[sender] = t_attempt + airtime
    new_state = LinkState(kept, ov_bad, (busy[0], busy[1]))
    if not delivered:
        return new_state, Delivery(False, math.inf, attempts)
    # Rate-limited radios: the wait for the air and the airtime replace T_succ (which then
    # bounds them, for the delay bound); others keep T_succ.
    last = airtime if params.air_rate_bps > 0.0 else params.t_success_s
    delay = (t_air - t) + (attempts - 1) * params.retry_spacing_s + last + extra_delay_s
    if include_computation_delay:
        delay += params.tau_c_s
    return new_state, Delivery(True, delay, attempts)


class GilbertElliottLink:
    """The sampled channel of one radio link (lockstep simulator and radio emulator).

    Parameters
    ----------
    params : ChannelParams
    rng : numpy.random.Generator
        Seeded by the caller; the link is deterministic given it.
    override : LossOverride, optional
        Extra bursty losses (scenario studies).
    extra_delay_s : float
        Constant latency added to every delivery [s].
    include_computation_delay : bool
        Add ``tau_c`` to every delivery (default True, for the lockstep simulator).
    distance_resolution_m, speed_resolution_mps : float
        The per-slot chain is recomputed when the distance or the relative speed moved more
        than this since the last computation (the exact chain costs ~0.1 ms); 0 recomputes at
        every packet. At 0.5 m, ``pi_B`` moves by under 1 % between recomputes at 400 m.

    Examples
    --------
    >>> from onboard.units.delay import load_channel
    >>> link = GilbertElliottLink(load_channel(), np.random.default_rng(1))
    >>> link.transmit(0.0, d_m=100.0, v_rel_mps=5.0)
    Delivery(delivered=True, delay_s=0.0044, attempts=1)
    """

    def __init__(
        self,
        params: ChannelParams,
        rng: np.random.Generator,
        *,
        override: LossOverride | None = None,
        extra_delay_s: float = 0.0,
        include_computation_delay: bool = True,
        distance_resolution_m: float = 0.5,
        speed_resolution_mps: float = 0.1,
    ) -> None:
        if not isinstance(rng, np.random.Generator):
            raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
        if not (math.isfinite(extra_delay_s) and extra_delay_s >= 0.0):
            raise ValueError(f"extra_delay_s must be >= 0 s, got {extra_delay_s!r}")
        for name, v in (("distance_resolution_m", distance_resolution_m),
                        ("speed_resolution_mps", speed_resolution_mps)):
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"{name} must be >= 0, got {v!r}")
        self.params = params
        self.override = override
        self.extra_delay_s = float(extra_delay_s)
        self.include_computation_delay = bool(include_computation_delay)
        self._rng = rng
        self._res = (float(distance_resolution_m), float(speed_resolution_mps))
        self._state = LinkState()
        self._cached: tuple[float, float, GilbertElliott] | None = None

    @property
    def state(self) -> LinkState:
        return self._state

    def chain(self, d_m: float, v_rel_mps: float) -> GilbertElliott:
        """The per-slot chain used at this geometry (cached within the resolutions)."""
        c = self._cached
        if (c is None or abs(d_m - c[0]) > self._res[0] or abs(v_rel_mps - c[1]) > self._res[1]):
            c = (float(d_m), float(v_rel_mps), ge_params(d_m, v_rel_mps, self.params))
            self._cached = c
        return c[2]

    def transmit(self, t: float, d_m: float, v_rel_mps: float, nbytes: int = 0,
                 sender: int = 0) -> Delivery:
        """Send one packet of ``nbytes`` from radio ``sender`` (0/1) at ``t`` [s], antennas
        ``d_m`` [m] apart, relative speed [m/s]."""
        self._state, out = transmit(
            self._state, t, self.chain(d_m, v_rel_mps), self.params, self._rng,
            self.override, self.extra_delay_s, self.include_computation_delay, nbytes, sender,
        )
        return out
