"""Late answers per distance band: the measurable form of the thesis' claim that the network
estimate suits the controller (issue 15).

An *exchange* starts with a give-way request that is not a resend and ends with the first
answer the give-way accepts (a reception used for its set). It is late when the answer came
later than the lead the request was timed with (``lead_s``: every try epsilon needs, each
``2 tau + latency``; ``answer_s`` where a log has no ``lead_s``), or never came although the
lead has passed. By the delay estimator's definition (losses count as later than any bound)
the share of late exchanges is at most epsilon, and Assumption 8.1 makes that a claim per
distance band: the shares are counted per band of the distance at the request.

In the article's message flow a request also schedules communication times at which the
stand-on sends unasked: each is an exchange of its own, opened at its time with the
request's lead, until a later request replaces the times not yet come
(:func:`exchange_starts`).

The lockstep simulator fills ``summary.json``'s ``answers_by_distance`` with it, the
analysis recomputes it from the logs, the campaign sums it over runs.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from typing import Any

#: Width of a distance band [m]: the channel file's default ``distance_band_m`` (the width
#: of Assumption 8.1's bands in which the estimator takes the link as constant).
BAND_M = 10.0


def request_details(t_s: float, details: dict) -> tuple[float, bool, float, tuple]:
    """``(t_s, retry, lead_s, schedule_s)`` of one ``request`` event (its details as
    logged; ``answer_s`` where an older log has no ``lead_s``)."""
    return (float(t_s), bool(details.get("retry")),
            float(details.get("lead_s", details.get("answer_s", 0.0))),
            tuple(float(x) for x in details.get("schedule_s", ())))


def exchange_starts(requests: Iterable[tuple[float, bool, float, tuple]]
                    ) -> list[tuple[float, bool, float]]:
    """The exchanges' starts ``(t_s, retry, lead_s)`` in time order, from the requests
    ``(t_s, retry, lead_s, schedule_s)`` (:func:`request_details`): each request, and each
    communication time it scheduled that no later request replaced before it came."""
    out: list[tuple[float, bool, float]] = []
    for t, retry, lead, schedule in sorted(requests, key=lambda r: r[0]):
        out = [x for x in out if x[0] <= t]  # scheduled times still to come are replaced
        out.append((t, retry, lead))
        out.extend((t_c, False, lead) for t_c in schedule if t_c > t)
    return out


def late_exchanges(requests: Iterable[tuple[float, bool, float]], answers: Iterable[float],
                   t_end_s: float) -> list[tuple[float, bool]]:
    """``(t_request_s, late)`` per exchange.

    Parameters
    ----------
    requests : iterable of (t_s, retry, lead_s)
        The give-way's requests in time order; ``retry`` marks a resend of the open exchange.
    answers : iterable of float
        Times [s] of the answers the give-way accepted.
    t_end_s : float
        End of the run [s]: an exchange still open then counts only if its lead has passed.
    """
    timeline = sorted([(t, 0, retry, lead) for t, retry, lead in requests]
                      + [(t, 1, False, 0.0) for t in answers])
    out: list[tuple[float, bool]] = []
    open_: tuple[float, float] | None = None
    for t, is_answer, retry, lead in timeline:
        if is_answer:
            if open_ is not None:
                out.append((open_[0], t - open_[0] > open_[1] + 1e-9))
                open_ = None
        elif not retry or open_ is None:
            if open_ is not None:  # a new exchange while one was open: that one was lost
                out.append((open_[0], True))
            open_ = (t, lead)
    if open_ is not None and t_end_s - open_[0] > open_[1]:
        out.append((open_[0], True))
    return out


def by_distance(exchanges: Iterable[tuple[float, bool]], distance_m: Callable[[float], float],
                band_m: float = BAND_M) -> list[dict[str, Any]]:
    """Exchanges and late ones per distance band (of the distance at the request)."""
    bands: dict[int, list[int]] = {}
    for t, late in exchanges:
        k = int(math.floor(distance_m(t) / band_m))
        n = bands.setdefault(k, [0, 0])
        n[0] += 1
        n[1] += int(late)
    return [{"band_lo_m": k * band_m, "band_hi_m": (k + 1) * band_m, "exchanges": n,
             "late": late, "share_late": late / n} for k, (n, late) in sorted(bands.items())]


def merge_bands(per_run: Iterable[list[dict[str, Any]]], epsilon: float | None
                ) -> dict[str, Any]:
    """Bands of several runs summed (campaign aggregate), each set against ``epsilon``."""
    acc: dict[float, list[float]] = {}
    for bands in per_run:
        for b in bands or ():
            n = acc.setdefault(b["band_lo_m"], [b["band_hi_m"], 0, 0])
            n[1] += b["exchanges"]
            n[2] += b["late"]
    rows = [{"band_lo_m": lo, "band_hi_m": hi, "exchanges": int(n), "late": int(late),
             "share_late": late / n if n else None,
             "within_epsilon": None if epsilon is None or not n else late / n <= epsilon}
            for lo, (hi, n, late) in sorted(acc.items())]
    return {"epsilon": epsilon, "bands": rows,
            "all_within_epsilon": (None if epsilon is None or not rows
                                   else all(r["within_epsilon"] for r in rows))}
