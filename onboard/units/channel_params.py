"""The channel file's parameters: :class:`ChannelParams` (read from a file by
:func:`onboard.config.channels.load_channel`).

One TOML file describes one radio link: link budget, fading, ARQ timing and the delay bound's
``epsilon`` and distance band (``docs/channel.md`` lists every field with its unit and range).
A bad file raises :class:`ChannelParamsError` naming the field and the allowed range. The maths
on these parameters is in :mod:`onboard.units.channel_model`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = [
    "CHANNEL_FORMAT_VERSION",
    "ChannelParams",
    "ChannelParamsError",
    "SPEED_OF_LIGHT_MPS",
]

SPEED_OF_LIGHT_MPS = 299_792_458.0
CHANNEL_FORMAT_VERSION = 1

# IEEE 802.11-2016 Table 17-18: minimum receiver sensitivity of the OFDM (802.11a/g) rates in a
# 20 MHz channel; the lowest rate's -82 dBm is the link threshold of channel.md.
_RATES_80211G_BPS = (6e6, 9e6, 12e6, 18e6, 24e6, 36e6, 48e6, 54e6)
_SENS_80211G_DBM = (-82.0, -81.0, -79.0, -77.0, -74.0, -70.0, -66.0, -65.0)

# Allowed ranges (inclusive) of the scalar fields: wide on purpose, they catch unit slips
# (ms for s, dBW for dBm, dB for linear), not design choices.
_RANGES: dict[str, tuple[float, float]] = {
    "tx_power_dbm": (-30.0, 40.0),
    "sensitivity_dbm": (-130.0, -20.0),
    "carrier_hz": (1e8, 1e11),
    "path_loss_exponent": (1.5, 6.0),
    "path_loss_ref_m": (1e-2, 1e3),
    "path_loss_excess_db": (-20.0, 80.0),
    "rice_k_db": (-40.0, 40.0),
    "v_rel_floor_mps": (0.0, 100.0),
    "slot_s": (1e-6, 1.0),
    "retry_limit": (1, 1000),
    "retry_spacing_s": (1e-6, 10.0),
    "t_success_s": (1e-7, 10.0),
    "t_timeout_s": (1e-7, 10.0),
    "tau_c_s": (0.0, 10.0),
    "epsilon": (1e-12, 0.5),
    "distance_band_m": (1e-3, 1e5),
    "mtu_bytes": (16, 65507),
    "air_rate_bps": (0.0, 1e11),
    "tdm_window_s": (0.0, 10.0),
    "bit_error_rate": (0.0, 1e-2),
}
#: Integer-valued fields among ``_RANGES``.
_INTEGER_FIELDS = ("retry_limit", "mtu_bytes")
_GE_MODELS = ("exact", "lcr")
_TEXT_FIELDS = ("name", "description", "source")


class ChannelParamsError(ValueError):
    """A channel parameter (file) is invalid; ``field`` names the offending field."""

    def __init__(self, field_name: str, message: str, path: str | None = None) -> None:
        where = f"{path}: " if path else ""
        super().__init__(f"{where}{field_name}: {message}")
        self.field = field_name
        self.path = path


def _check_number(name: str, value: Any) -> float:
    lo, hi = _RANGES[name]
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise ChannelParamsError(name, f"must be a number in [{lo:g}, {hi:g}], got {value!r}")
    v = float(value)
    if not (math.isfinite(v) and lo <= v <= hi):
        raise ChannelParamsError(name, f"must be in [{lo:g}, {hi:g}], got {value!r}")
    return v


@dataclass(frozen=True, slots=True)
class ChannelParams:
    """Parameters of the radio link model and of the delay bound (one channel file).

    Parameters
    ----------
    tx_power_dbm : float
        Transmit power ``P_t`` [dBm], antenna gains included.
    sensitivity_dbm : float
        Receiver sensitivity ``P_th`` [dBm]: the envelope threshold of the loss model.
    carrier_hz : float
        Carrier frequency ``f_c`` [Hz]; sets the wavelength of Doppler and free-space loss.
    path_loss_exponent : float
        Log-distance exponent ``n`` (2: free space; measured air-to-air 2.0-2.6).
    path_loss_ref_m : float
        Reference distance ``d0`` [m] of the log-distance law; shorter distances are held at it.
    path_loss_excess_db : float
        Loss at ``d0`` above free space, ``L_x`` [dB] (cables, antenna pattern, body).
    rice_k_db : float
        Rice factor ``K`` [dB] (LOS over scattered power); -40 dB is practically Rayleigh.
    v_rel_floor_mps : float
        Smallest relative speed used for Doppler [m/s]: scatterers and hover motion keep the
        channel from freezing when the agents are still relative to each other.
    ge_model : {"exact", "lcr"}
        How the per-slot Gilbert-Elliott chain is computed
        (:func:`onboard.units.channel_model.ge_params`).
    slot_s : float
        Slot ``T`` [s]: the airtime of one transmission attempt, the chain's time step.
    retry_limit : int
        ``M``: attempts per packet, first one included.
    retry_spacing_s : float
        ``Delta`` [s]: start-to-start time of consecutive attempts of one packet; the chain
        advances ``Delta / T`` slots between them (``P^(Delta/T)``). Spacing retries by about
        the coherence time (0.2-0.4 / f_D) decorrelates them.
    t_success_s : float
        ``T_succ`` [s]: one-way delay of an attempt that gets through (airtime and stack).
    t_timeout_s : float
        ``T_to`` [s]: how long the sender waits for the ACK before it counts an attempt lost
        (used by the transport; ``T_succ <= T_to <= Delta``).
    tau_c_s : float
        Computation delay ``tau_c`` [s] added to every delivery (encoding, decoding, the step
        that answers).
    epsilon : float
        ``epsilon``: allowed probability of a delay above ``tau_max`` (loss included).
    distance_band_m : float
        ``delta_d`` [m] of Assumption 8.1: the statistics are taken as constant while the
        distance stays within this of the distance of the last estimate.
    mtu_bytes : int
        Largest datagram the radio carries in one packet [B] (SiK 252, ESP-NOW 250,
        Crazyradio P2P 60, UDP over Wi-Fi 1472); the transport fragments larger messages.
    air_rate_bps : float
        Air data rate [bit/s] that limits throughput: a packet occupies the air for
        ``8 nbytes / air_rate_bps`` and packets queue behind each other (0: no limit, the
        airtime is in ``T_succ``).
    tdm_window_s : float
        TDM half-frame [s]: each of the two radios may transmit only in its own window, the
        windows alternating (SiK MAX_WINDOW; 0: no TDM).
    bit_error_rate : float
        Independent bit errors on top of fading [1/bit]: an attempt of ``n`` bytes is lost
        with ``1 - (1 - ber)^(8 n)`` (size-dependent loss, ESP-NOW long range).
    rates_bps : tuple of float
        PHY rates [bit/s], increasing, for the authors' rate-based bound.
    rate_sensitivities_dbm : tuple of float
        Minimum received power [dBm] of each rate (same length as ``rates_bps``).
    name, description, source : str
        Free text: what link this is, where the numbers come from.
    """

    tx_power_dbm: float = 16.0
    sensitivity_dbm: float = -82.0
    carrier_hz: float = 2.4e9
    path_loss_exponent: float = 2.0
    path_loss_ref_m: float = 1.0
    path_loss_excess_db: float = 0.0
    rice_k_db: float = 10.0
    v_rel_floor_mps: float = 0.2
    ge_model: str = "exact"
    slot_s: float = 1e-3
    retry_limit: int = 7
    retry_spacing_s: float = 5e-3
    t_success_s: float = 0.4e-3
    t_timeout_s: float = 2e-3
    tau_c_s: float = 4e-3
    epsilon: float = 1e-3
    distance_band_m: float = 10.0
    mtu_bytes: int = 1472
    air_rate_bps: float = 0.0
    tdm_window_s: float = 0.0
    bit_error_rate: float = 0.0
    rates_bps: tuple[float, ...] = _RATES_80211G_BPS
    rate_sensitivities_dbm: tuple[float, ...] = _SENS_80211G_DBM
    name: str = "default"
    description: str = ""
    source: str = ""

    def __post_init__(self) -> None:
        for name in _RANGES:
            value = _check_number(name, getattr(self, name))
            if name in _INTEGER_FIELDS:
                if not float(getattr(self, name)).is_integer():
                    raise ChannelParamsError(name, f"must be an integer, got {value!r}")
                value = int(value)
            object.__setattr__(self, name, value)
        if self.ge_model not in _GE_MODELS:
            raise ChannelParamsError("ge_model", f"must be one of {_GE_MODELS}, got "
                                     f"{self.ge_model!r}")
        for name in _TEXT_FIELDS:
            if not isinstance(getattr(self, name), str):
                raise ChannelParamsError(name, f"must be a string, got {getattr(self, name)!r}")
        if not self.slot_s <= self.retry_spacing_s:
            raise ChannelParamsError(
                "retry_spacing_s", f"must be >= slot_s={self.slot_s!r}, got "
                f"{self.retry_spacing_s!r} (an attempt lasts one slot)")
        if not self.t_success_s <= self.t_timeout_s:
            raise ChannelParamsError(
                "t_timeout_s", f"must be >= t_success_s={self.t_success_s!r}, got "
                f"{self.t_timeout_s!r}")
        if not self.t_timeout_s <= self.retry_spacing_s:
            raise ChannelParamsError(
                "retry_spacing_s", f"must be >= t_timeout_s={self.t_timeout_s!r}, got "
                f"{self.retry_spacing_s!r} (a retry follows the timeout)")
        rates = self._check_table("rates_bps", self.rates_bps, 1e3, 1e11)
        sens = self._check_table("rate_sensitivities_dbm", self.rate_sensitivities_dbm,
                                 -130.0, -20.0)
        if len(rates) != len(sens):
            raise ChannelParamsError(
                "rate_sensitivities_dbm", f"needs one entry per rate ({len(rates)}), got "
                f"{len(sens)}")
        if any(b <= a for a, b in zip(rates, rates[1:], strict=False)):
            raise ChannelParamsError("rates_bps", f"must be strictly increasing, got {rates}")
        object.__setattr__(self, "rates_bps", rates)
        object.__setattr__(self, "rate_sensitivities_dbm", sens)

    @staticmethod
    def _check_table(name: str, value: Any, lo: float, hi: float) -> tuple[float, ...]:
        try:
            vals = tuple(float(v) for v in value if not isinstance(v, bool))
            ok = len(vals) == len(value) and len(vals) > 0
        except (TypeError, ValueError):
            ok = False
        if not ok or not all(math.isfinite(v) and lo <= v <= hi for v in vals):
            raise ChannelParamsError(
                name, f"must be a non-empty list of numbers in [{lo:g}, {hi:g}], got {value!r}")
        return vals

    def airtime_s(self, nbytes: int) -> float:
        """Air occupancy [s] of one packet of ``nbytes`` at ``air_rate_bps`` (0 if unlimited)."""
        return 8.0 * nbytes / self.air_rate_bps if self.air_rate_bps > 0.0 else 0.0

    def size_loss(self, nbytes: int) -> float:
        """Probability that bit errors lose one attempt of ``nbytes`` (fading aside)."""
        return -math.expm1(8.0 * nbytes * math.log1p(-self.bit_error_rate))

    @property
    def rice_k(self) -> float:
        """Rice factor ``K`` (linear)."""
        return 10.0 ** (self.rice_k_db / 10.0)

    @property
    def wavelength_m(self) -> float:
        """Carrier wavelength ``lambda = c / f_c`` [m] (0.125 m at 2.4 GHz)."""
        return SPEED_OF_LIGHT_MPS / self.carrier_hz

    def replace(self, **changes: Any) -> ChannelParams:
        """A copy with ``changes`` applied and validated (unknown names raise)."""
        unknown = set(changes) - {f.name for f in dataclasses.fields(self)}
        if unknown:
            name = sorted(unknown)[0]
            raise ChannelParamsError(name, "is not a channel parameter")
        return dataclasses.replace(self, **changes)

    def to_toml(self) -> str:
        """The channel file text of these parameters (what
        :func:`onboard.config.channels.load_channel` reads)."""
        lines = [f"format_version = {CHANNEL_FORMAT_VERSION}"]
        for f in dataclasses.fields(self):
            lines.append(f"{f.name} = {_toml_value(getattr(self, f.name))}")
        return "\n".join(lines) + "\n"


def _toml_value(v: Any) -> str:
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'
    if isinstance(v, tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, int):
        return str(v)
    return repr(float(v))




