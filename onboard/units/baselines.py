"""Baseline give-way units behind the same interface as ``A_G`` (for comparisons):
periodic requests, and continuous exact knowledge of the stand-on (no radio).

``A_G`` itself is :class:`onboard.units.giveway.GiveWayUnit`.
"""

from __future__ import annotations

import dataclasses

from onboard.units.giveway import GiveWayConfig, GiveWayUnit


class PeriodicGiveWayUnit(GiveWayUnit):
    """Baseline: requests ``S_S`` every ``period_s`` (10 Hz default), same safety logic; one
    request per ``S_S`` (no scheduled communication times)."""

    def __init__(self, cfg: GiveWayConfig, period_s: float = 0.1, t0: float = 0.0) -> None:
        super().__init__(dataclasses.replace(cfg, request_period_s=period_s,
                                             schedule_entries=0), t0)


class IdealGiveWayUnit(GiveWayUnit):
    """Baseline: continuous exact knowledge of the stand-on (``LocalState.peer_*``), no radio."""

    def __init__(self, cfg: GiveWayConfig, t0: float = 0.0) -> None:
        super().__init__(dataclasses.replace(cfg, ideal=True, schedule_entries=0), t0)
