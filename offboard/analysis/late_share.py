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


def request_details(t_s: float, details: dict) -> tuple[float, bool, float, tuple, Any]:
    """``(t_s, retry, lead_s, schedule_s, seq)`` of one ``request`` event (its details as
    logged; ``answer_s`` where an older log has no ``lead_s``)."""
    return (float(t_s), bool(details.get("retry")),
            float(details.get("lead_s", details.get("answer_s", 0.0))),
            tuple(float(x) for x in details.get("schedule_s", ())), details.get("seq"))


def exchange_starts(requests: Iterable[tuple[float, bool, float, tuple, Any]]
                    ) -> list[tuple[float, bool, float, Any]]:
    """The exchanges' starts ``(t_s, retry, lead_s, key)`` in time order, from the requests
    ``(t_s, retry, lead_s, schedule_s, seq)`` (:func:`request_details`): each request (key:
    its seq), and each communication time it scheduled (key: ``seq + j``, the ``reply_to``
    of its ``S_S``) that no later request replaced before it came."""
    out: list[tuple[float, bool, float, Any]] = []
    for t, retry, lead, schedule, seq in sorted(requests, key=lambda r: r[0]):
        out = [x for x in out if x[0] <= t]  # scheduled times still to come are replaced
        out.append((t, retry, lead, seq))
        out.extend((t_c, False, lead, None if seq is None else seq + j)
                   for j, t_c in enumerate(schedule, start=1) if t_c > t)
    return out


def late_exchanges(starts: Iterable[tuple], answers: Iterable[float | tuple[float, Any]],
                   t_end_s: float) -> list[tuple[float, bool]]:
    """``(t_start_s, late)`` per exchange.

    Parameters
    ----------
    starts : iterable of (t_s, retry, lead_s) or (t_s, retry, lead_s, key)
        Exchange starts (:func:`exchange_starts`); ``retry`` marks a resend, which joins the
        newest open exchange.
    answers : iterable of float or (float, key)
        Times [s] of the answers the give-way accepted, with the ``reply_to`` they carried.
    t_end_s : float
        End of the run [s]: an exchange still open then counts only if its lead has passed.

    An answer closes its own exchange (by key; without one, the newest open exchange), on
    time if it came within that exchange's lead, and every exchange opened before it as
    late: data newer than theirs came, theirs never did. Exchanges may overlap (scheduled
    times closer together than a round trip); in the thesis' flow one is open at a time.
    """
    timeline = sorted([(x[0], 0, x[1], x[2], x[3] if len(x) > 3 else None) for x in starts]
                      + [(a, 1, False, 0.0, None) if isinstance(a, int | float)
                         else (a[0], 1, False, 0.0, a[1]) for a in answers],
                      key=lambda e: (e[0], e[1]))
    out: list[tuple[float, bool]] = []
    open_: dict[Any, tuple[float, float]] = {}  # key -> (start, lead), oldest first
    alias: dict[Any, Any] = {}
    for n, (t, is_answer, retry, lead, key) in enumerate(timeline):
        if not is_answer:
            if retry and open_:
                alias[key] = next(reversed(open_))  # a resend of the newest open exchange
                continue
            open_[key if key is not None else ("_", n)] = (t, lead)
            continue
        k = alias.get(key, key) if key is not None else (next(reversed(open_)) if open_
                                                           else None)
        if k not in open_:
            continue  # an answer to an exchange closed already
        t_k = open_[k][0]
        for other in [o for o, (t_o, _) in open_.items() if t_o < t_k]:
            out.append((open_.pop(other)[0], True))
        t0, lead0 = open_.pop(k)
        out.append((t0, t - t0 > lead0 + 1e-9))
    out += [(t0, True) for t0, lead in open_.values() if t_end_s - t0 > lead]
    return sorted(out)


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
