"""Late answers per distance band (offboard.analysis.late_share): exchange bookkeeping, the
bands, the campaign sum against epsilon, and the sim summary carrying them."""

from __future__ import annotations

import pytest

from offboard.analysis.late_share import by_distance, late_exchanges, merge_bands
from offboard.campaign import aggregate


def test_exchanges_late_lost_and_open():
    requests = [(0.0, False, 0.1), (0.05, True, 0.1),  # answered at 0.08: in time
                (1.0, False, 0.1),                      # answered at 1.3: late
                (2.0, False, 0.1), (3.0, False, 0.1),   # 2.0 never answered: lost
                (9.95, False, 0.1)]                     # open at the end, lead not passed
    answers = [0.08, 1.3, 3.05]
    assert late_exchanges(requests, answers, 10.0) == [(0.0, False), (1.0, True), (2.0, True),
                                                       (3.0, False)]
    # The same exchange still open past its lead at the end counts as late.
    assert late_exchanges([(9.0, False, 0.1)], [], 10.0) == [(9.0, True)]


def test_bands_and_their_sum_against_epsilon():
    ex = [(0.0, False), (1.0, True), (2.0, False), (3.0, False)]
    bands = by_distance(ex, lambda t: 5.0 if t < 1.5 else 25.0)
    assert [(b["band_lo_m"], b["exchanges"], b["late"]) for b in bands] == [(0.0, 2, 1),
                                                                           (20.0, 2, 0)]
    total = merge_bands([bands, bands], 0.01)
    assert [(b["exchanges"], b["late"], b["within_epsilon"]) for b in total["bands"]] == [
        (4, 2, False), (4, 0, True)]
    assert total["all_within_epsilon"] is False


def test_campaign_aggregate_sums_the_bands():
    band = {"band_lo_m": 0.0, "band_hi_m": 10.0, "exchanges": 10, "late": 0,
            "share_late": 0.0}
    rec = [{"index": i, "seed": i, "overrides": {}, "error": None, "wall_s": 1.0,
            "summary": {"violations_min": 0, "violations_max": 0, "min_separation_m": 3.0,
                        "duration_s": 60.0, "messages": {"tx": {}}, "epsilon": 1e-3,
                        "answers_by_distance": [band]}} for i in range(3)]
    agg = aggregate(rec)
    assert agg.answers_by_distance["bands"][0]["exchanges"] == 30
    assert agg.answers_by_distance["all_within_epsilon"] is True


@pytest.mark.slow
def test_sim_summary_has_the_bands_within_epsilon():
    from sim_bridge.lockstep import run

    s = run("relay", vehicle_model="kinematic")
    bands = s["answers_by_distance"]
    assert sum(b["exchanges"] for b in bands) > 20
    # The default link at the relay's 1.5-13 m: every answer within its bound.
    assert all(b["share_late"] <= s["epsilon"] for b in bands)


def test_overlapping_scheduled_exchanges_are_matched_by_reply_to():
    """The article's flow: times closer together than a round trip are open at once; each
    answer closes its own (by reply_to), and an answer to a later one closes the earlier
    ones as late (lost). A later request replaces the times not yet come."""
    from offboard.analysis.late_share import exchange_starts

    reqs = [(0.0, False, 0.6, (1.0, 1.1, 1.2, 5.0), 10),  # times 1.0, 1.1, 1.2: 11, 12, 13
            (2.0, False, 0.6, (), 20)]                      # replaces 5.0 (14) before it came
    starts = exchange_starts(reqs)
    assert [(t, k) for t, _, _, k in starts] == [(0.0, 10), (1.0, 11), (1.1, 12), (1.2, 13),
                                                 (2.0, 20)]
    # Each 0.58 s after its time (in time); 12's answer lost, so 13's closes it as late;
    # 20 answered after 0.7 s (late).
    answers = [(0.58, 10), (1.58, 11), (1.78, 13), (2.7, 20)]
    assert late_exchanges(starts, answers, 10.0) == [(0.0, False), (1.0, False), (1.1, True),
                                                     (1.2, False), (2.0, True)]
    # Matched by time alone (the newest open exchange), 11 would have been closed by 10's
    # successor and counted late: the keys are what makes pipelined exchanges right.
    assert late_exchanges(starts, [t for t, _ in answers], 10.0)[1] == (1.0, True)
