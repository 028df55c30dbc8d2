"""Run-folder log: round trip, non-finite values, validation, kill and truncation recovery."""

from __future__ import annotations

import json
import math
import os
import signal
import struct
import subprocess
import sys
import textwrap
import zlib
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from onboard.logs.flightlog import (
    FORMAT_VERSION,
    META_CLOSE,
    META_FORMAT,
    TOPIC_SCHEMAS,
    MissingTopicError,
    RunLogger,
    UnsupportedFormatError,
    read_agent_log,
    read_run,
    write_summary,
)

CONTROL_DT_S = 1.0 / 250.0  # the control rate of the lockstep simulator (issue 5)
# A kill loses the chunk in progress: at most chunk_close_s of log time plus the step that
# crossed the threshold (the close happens when that message arrives).
CHUNK_CLOSE_S = 1.0
KILL_LOSS_BOUND_S = CHUNK_CLOSE_S + CONTROL_DT_S


def _write_run(run_dir: Path, n_steps: int, rng: np.random.Generator) -> dict[str, list]:
    """Write a small give-way log at the real topic rates; return what was logged."""
    written: dict[str, list] = {"/state": [], "/prediction": [], "/radio": [], "/events": []}
    with RunLogger(run_dir, "give_way", metadata={"scenario": "unit", "seed": 7}) as log:
        for k in range(n_steps):
            t = k * CONTROL_DT_S
            p, v = rng.normal(size=3), rng.normal(size=3)
            log.state(t, p, v, p + 0.01, v - 0.01, q=np.array([1.0, 0.0, 0.0, 0.0]))
            log.setpoint(t, thrust_norm=0.5, q_sp=[1.0, 0.0, 0.0, 0.0])
            q = np.diag(rng.uniform(0.5, 2.0, size=3))
            log.prediction(t, [{"center": p, "shape": q}, (p + 1.0, 2.0 * q)])
            written["/state"].append((t, p, v))
            written["/prediction"].append((t, p, q))
            if k % 25 == 0:
                log.radio(t, "tx", "request", k, 48, delivered=bool(k % 2))
                log.radio(t, "rx", "stand_on_data", k, 120, delay_s=0.02)
                log.event(t, "request", k=k)
                written["/radio"].append(t)
                written["/events"].append(t)
        segment = {"t0": 0.0, "t1": 1.0, "points": [[0, 0, 0], [1, 1, 1]]}
        log.trajectory(0.5, {"segments": [segment]})
    return written


def test_round_trip_is_exact(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    written = _write_run(tmp_path, 300, rng)
    log = read_agent_log(tmp_path / "give_way.mcap")
    assert log.lost.complete and not log.lost.anything_lost
    assert log.agent == "give_way" and log.format_version == FORMAT_VERSION
    assert log.metadata[META_FORMAT]["scenario"] == "unit"
    assert log.metadata[META_CLOSE]["nonfinite_values"] == "0"
    states = log.records("/state")
    assert len(states) == len(written["/state"])
    for rec, (t, p, v) in zip(states, written["/state"], strict=True):
        # JSON float repr round-trips binary64 exactly, so equality (not a tolerance) holds.
        assert rec["t"] == t and rec["p"] == p.tolist() and rec["v"] == v.tolist()
    pred = log.records("/prediction")[17]
    t, p, q = written["/prediction"][17]
    assert pred["ellipsoids"][0] == {"center": p.tolist(), "shape": q.tolist()}
    assert pred["ellipsoids"][1]["shape"] == (2.0 * q).tolist()
    tx = [r for r in log.records("/radio") if r["direction"] == "tx"]
    assert [r["delivered"] for r in tx[:3]] == [False, True, False]
    assert log.records("/events")[1]["details"] == {"k": 25}
    assert log.records("/trajectory")[0]["segments"][0]["points"][1] == [1, 1, 1]
    assert log.column("/state", "p").shape == (300, 3)


def test_file_reads_with_the_mcap_library_and_schemas(tmp_path: Path) -> None:
    """The independent reference: the ``mcap`` package's readers (as Foxglove's) agree."""
    _write_run(tmp_path, 600, np.random.default_rng(2))
    path = tmp_path / "give_way.mcap"
    ours = read_agent_log(path)
    n_ours = {k: len(v) for k, v in ours.topics.items()}
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)  # seeking: footer, summary, chunk indexes
        summary = reader.get_summary()
        counts: dict[str, int] = {}
        last_log_time = -1
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
            rec = json.loads(message.data)
            assert set(json.loads(schema.data)["required"]) <= set(rec), channel.topic
            assert message.log_time == round(rec["t"] * 1e9) >= last_log_time
            last_log_time = message.log_time
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
        f.seek(0)
        radio = sum(1 for _ in make_reader(f).iter_messages(topics=["/radio"]))
        f.seek(0)
        metadata = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    assert counts == n_ours and radio == n_ours["/radio"]
    assert set(counts) <= set(TOPIC_SCHEMAS)
    stats = summary.statistics
    assert stats.message_count == sum(n_ours.values())
    assert stats.chunk_count == len(summary.chunk_indexes) == ours.lost.chunks_read
    by_topic = {summary.channels[c].topic: n for c, n in stats.channel_message_counts.items()}
    assert by_topic == n_ours
    assert stats.message_start_time == 0 and stats.message_end_time == round(599 * 4e6)
    assert metadata[META_FORMAT]["format_version"] == str(FORMAT_VERSION)
    # Every message index entry points at a message record of its channel and time.
    with open(path, "rb") as f:
        data = f.read()
    for ci in summary.chunk_indexes:
        assert data[ci.chunk_start_offset] == 0x06  # a Chunk record starts there
        assert ci.message_index_offsets and ci.compression == "zstd"
    # The footer's summary CRC covers the summary section and the footer's first fields.
    footer_at = len(data) - 8 - (1 + 8 + 20)
    summary_start, offsets_start, crc = struct.unpack_from("<QQI", data, footer_at + 9)
    assert zlib.crc32(data[summary_start : footer_at + 1 + 8 + 16]) == crc
    assert offsets_start > summary_start


def test_nonfinite_values_become_null_and_are_counted(tmp_path: Path) -> None:
    with RunLogger(tmp_path, "a") as log:
        log.state(0.0, [0, 0, 0], [0, 0, 0], [math.nan, 0, 0], [0, math.inf, -math.inf])
        log.log("/delay", 0.1, {"tau_max_s": np.float64("nan"), "ok": np.int64(3)})
        assert log.nonfinite_count == 4
    got = read_agent_log(tmp_path / "a.mcap")
    assert got.records("/state")[0]["p_est"] == [None, 0.0, 0.0]
    assert got.records("/delay")[0] == {"t": 0.1, "tau_max_s": None, "ok": 3}
    v_est = got.column("/state", "v_est")
    assert np.isnan(v_est[0, 1]) and np.isnan(v_est[0, 2])
    assert got.metadata[META_CLOSE]["nonfinite_values"] == "4"


@pytest.mark.parametrize(
    ("call", "needle"),
    [
        (lambda log: log.state(-1.0, [0] * 3, [0] * 3, [0] * 3, [0] * 3), "t must be finite"),
        (lambda log: log.state(math.nan, [0] * 3, [0] * 3, [0] * 3, [0] * 3), "t must be"),
        (lambda log: log.state(0.0, [0] * 2, [0] * 3, [0] * 3, [0] * 3), "p must have shape"),
        (lambda log: log.radio(0.0, "up", "ack", 1, 3), "direction"),
        (lambda log: log.radio(0.0, "tx", "ack", 1, -3), "nbytes"),
        (lambda log: log.log("State", 0.0, {}), "topic"),
        (lambda log: log.log(("/x",), 0.0, {}), "topic"),
        (lambda log: log.log("/loop", 1.0, {"t": 2.0}), "logged at t"),
        (lambda log: log.event(0.0, ""), "event type"),
        (lambda log: log.prediction(0.0, [([0, 0], np.eye(3))]), "ellipsoid"),
        (lambda log: log.trajectory(0.0, {"points": []}), "segments"),
    ],
)
def test_bad_input_is_rejected_by_name(tmp_path: Path, call, needle: str) -> None:
    with RunLogger(tmp_path, "a") as log, pytest.raises(ValueError, match=needle):
        call(log)


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [({"agent": "../x"}, "agent"), ({"agent": "a", "chunk_close_s": 0.0}, "chunk_close_s")],
)
def test_bad_logger_arguments(tmp_path: Path, kwargs: dict, needle: str) -> None:
    with pytest.raises(ValueError, match=needle):
        RunLogger(tmp_path, **kwargs)


def test_logging_after_close_is_an_error(tmp_path: Path) -> None:
    log = RunLogger(tmp_path, "a")
    log.close()
    log.close()  # idempotent
    with pytest.raises(ValueError, match="closed"):
        log.event(0.0, "request")


def test_chunks_close_on_log_time(tmp_path: Path) -> None:
    """10 s at 250 Hz with 1-s closing gives about ten chunks, not one 1-MiB chunk."""
    with RunLogger(tmp_path, "a", chunk_close_s=CHUNK_CLOSE_S) as log:
        for k in range(2500):
            log.log("/loop", k * CONTROL_DT_S, {"dt_s": CONTROL_DT_S})
    lost = read_agent_log(tmp_path / "a.mcap").lost
    assert lost.chunks_read in (10, 11)


def test_missing_topic_is_named(tmp_path: Path) -> None:
    with RunLogger(tmp_path, "a") as log:
        log.event(0.0, "request")
    log = read_agent_log(tmp_path / "a.mcap")
    with pytest.raises(MissingTopicError, match=r"topic /state missing \(present: /events\)"):
        log.records("/state")
    with pytest.raises(KeyError, match="field 'nope'"):
        log.column("/events", "nope")


def test_newer_format_is_refused(tmp_path: Path) -> None:
    from mcap.writer import Writer

    with open(tmp_path / "x.mcap", "wb") as f:
        w = Writer(f)
        w.start()
        w.add_metadata(META_FORMAT, {"format_version": str(FORMAT_VERSION + 1)})
        w.finish()
    with pytest.raises(UnsupportedFormatError, match="newer"):
        read_agent_log(tmp_path / "x.mcap")


def test_summary_is_atomic_json_with_null_for_nonfinite(tmp_path: Path) -> None:
    path = write_summary(tmp_path, {"seed": 3, "min_separation_m": math.inf})
    assert json.loads(path.read_text()) == {"seed": 3, "min_separation_m": None}
    assert [p.name for p in tmp_path.iterdir()] == ["summary.json"]  # no temporary left
    run = read_run(tmp_path)  # summary only, no logs: still a run folder
    assert run.summary == {"seed": 3, "min_separation_m": None} and run.agents == {}


def test_read_run_without_summary_says_so(tmp_path: Path) -> None:
    _write_run(tmp_path, 10, np.random.default_rng(3))
    run = read_run(tmp_path)
    assert run.summary is None and "missing" in run.summary_error
    assert list(run.agents) == ["give_way"]
    with pytest.raises(FileNotFoundError):
        read_run(tmp_path / "nope")


def test_truncation_at_random_offsets_never_raises(tmp_path: Path) -> None:
    """Cut the file anywhere: the reader returns a prefix of the messages and says so."""
    _write_run(tmp_path, 1500, np.random.default_rng(4))  # 6 s: ~7 chunks
    src = tmp_path / "give_way.mcap"
    data = src.read_bytes()
    full = read_agent_log(src)
    n_full = {k: len(v) for k, v in full.topics.items()}
    rng = np.random.default_rng(5)
    cuts = np.concatenate([[0, 1, 8, 9, 20], rng.integers(0, len(data), size=40)])
    for cut in cuts:
        part = tmp_path / "cut.mcap"
        part.write_bytes(data[:cut])
        got = read_agent_log(part)
        assert not got.lost.complete and got.lost.error
        assert got.lost.file_bytes == cut and got.lost.good_bytes <= cut
        for topic, recs in got.topics.items():
            assert recs == full.topics[topic][: len(recs)]  # a prefix, never garbage
            assert len(recs) <= n_full[topic]
        assert got.lost.describe().startswith("truncated")


@pytest.mark.parametrize("which", [1, 4, -1])
def test_flipped_bytes_skip_one_chunk_and_keep_the_rest(tmp_path: Path, which: int) -> None:
    """Damage inside a chunk costs that chunk (~1 s), not the rest of the file."""
    _write_run(tmp_path, 1500, np.random.default_rng(6))  # 6 s of log
    src = tmp_path / "give_way.mcap"
    data = bytearray(src.read_bytes())
    full = read_agent_log(src)
    with open(src, "rb") as f:  # the chunk index of the intact file says where chunks lie
        index = sorted(make_reader(f).get_summary().chunk_indexes,
                       key=lambda c: c.chunk_start_offset)
    big = [c for c in index if c.chunk_length > 1000][which]
    at = big.chunk_start_offset + big.chunk_length // 2
    data[at : at + 4] = bytes(b ^ 0xFF for b in data[at : at + 4])
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    got = read_agent_log(bad)  # must not raise
    assert got.lost.chunks_corrupt == 1 and got.lost.orphan_messages == 0
    assert "corrupt chunk" in got.lost.describe()
    n_full = len(full.topics["/state"])
    n_lost = n_full - len(got.topics["/state"])
    assert 0 < n_lost <= round(KILL_LOSS_BOUND_S / CONTROL_DT_S)
    full_t = {r["t"] for r in full.topics["/state"]}
    assert all(r["t"] in full_t for r in got.topics["/state"])


_WRITER_SCRIPT = textwrap.dedent(
    """
    import sys
    import numpy as np
    from onboard.logs.flightlog import RunLogger

    run_dir, stop_step = sys.argv[1], int(sys.argv[2])
    log = RunLogger(run_dir, "give_way", chunk_close_s=float(sys.argv[3]))
    dt = float(sys.argv[4])
    p = np.zeros(3)
    k = 0
    while True:
        t = k * dt
        log.state(t, p, p, p, p)
        log.prediction(t, [(p, np.eye(3))])
        if k == stop_step:
            print(repr(t), flush=True)
            sys.stdin.readline()  # wait here, chunk in progress in memory, until killed
        elif stop_step < 0 and k % 50 == 0:
            print(repr(t), flush=True)
        k += 1
    """
)


def _spawn_writer(tmp_path: Path, stop_step: int) -> subprocess.Popen:
    script = tmp_path / "writer.py"
    script.write_text(_WRITER_SCRIPT)
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    return subprocess.Popen(
        [sys.executable, str(script), str(tmp_path / "run"), str(stop_step),
         str(CHUNK_CLOSE_S), str(CONTROL_DT_S)],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env,
    )


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_sigkill_loses_at_most_the_open_chunk(tmp_path: Path, seed: int) -> None:
    """SIGKILL a writer at a random log time: the file reads up to its last closed chunk."""
    stop_step = int(np.random.default_rng(seed).integers(300, 1500))
    proc = _spawn_writer(tmp_path, stop_step)
    try:
        t_kill = float(proc.stdout.readline())
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        proc.kill()
        proc.stdout.close()
        proc.stdin.close()
    got = read_agent_log(tmp_path / "run" / "give_way.mcap")
    assert not got.lost.complete
    assert got.lost.chunks_corrupt == 0
    assert got.lost.last_t is not None
    assert t_kill - KILL_LOSS_BOUND_S <= got.lost.last_t <= t_kill
    # Everything before the last closed chunk is there, step by step.
    ts = [r["t"] for r in got.records("/state")]
    assert ts == [k * CONTROL_DT_S for k in range(len(ts))]


def test_sigkill_while_writing_flat_out(tmp_path: Path) -> None:
    """Kill during writing (not at a pause): the loss bound holds against the last t seen."""
    proc = _spawn_writer(tmp_path, -1)
    try:
        t_seen = 0.0
        while t_seen < 3.0:
            t_seen = float(proc.stdout.readline())
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        proc.kill()
        proc.stdout.close()
        proc.stdin.close()
    got = read_agent_log(tmp_path / "run" / "give_way.mcap")
    # The child may have run on after the line we read, so t_seen is a lower bound on t_kill.
    assert got.lost.last_t is not None and got.lost.last_t >= t_seen - KILL_LOSS_BOUND_S
    assert got.lost.chunks_corrupt == 0


def test_cylindrical_trajectory_is_logged_and_evaluates_back(tmp_path: Path) -> None:
    """The formation's trajectories (phi, z on a circle) are logged in the documented
    cylindrical form and the analysis evaluates them back to the same ENU positions."""
    from offboard.analysis.series import reference_from_trajectories
    from onboard.trajectories.cylindrical import CylindricalTrajectory
    from onboard.trajectories.trajectory import Trajectory

    # phi from 0 to 3 rad over two cubic segments, z 1 -> 1.6 m, on r = 2 m about (0.5, -1).
    phase_z = Trajectory.from_points(
        [[[0.0, 1.0], [0.3, 1.0], [0.7, 1.1], [1.0, 1.2]],
         [[1.0, 1.2], [1.6, 1.3], [2.4, 1.6], [3.0, 1.6]]], [0.0, 2.0, 5.0])
    cyl = CylindricalTrajectory(phase_z, 2.0, [0.5, -1.0])
    with RunLogger(tmp_path, "stand_on") as log:
        log.trajectory(0.0, cyl)
    rec = read_agent_log(tmp_path / "stand_on.mcap").records("/trajectory")[0]
    assert rec["kind"] == "cylindrical" and rec["radius_m"] == 2.0
    assert rec["center_m"] == [0.5, -1.0] and len(rec["segments"]) == len(phase_z.segments)
    t = np.linspace(-1.0, 6.0, 71)  # outside the span the ends hold
    np.testing.assert_allclose(reference_from_trajectories([rec], t),
                               cyl.eval(np.clip(t, 0.0, 5.0)), atol=1e-12)


def test_unknown_trajectory_kind_is_refused(tmp_path: Path) -> None:
    with RunLogger(tmp_path, "stand_on") as log, pytest.raises(ValueError, match="kind"):
        log.trajectory(0.0, {"kind": "spline", "segments": []})
