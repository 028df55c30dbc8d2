"""The run folder's Foxglove topics (docs/run-folder.md): ``/foxglove/pose`` and
``/foxglove/p_s`` are written at 10 Hz beside ``/state`` and ``/prediction``, under
Foxglove's schema names, with the fields of Foxglove's own schemas (checked against the
protobuf descriptors the foxglove SDK ships), and ``/state`` / ``/prediction`` are as
before."""

from __future__ import annotations

import json

import numpy as np
import pytest

from onboard.logs.flightlog import RunLogger, read_agent_log


def _log_one_second(tmp_path):
    log = RunLogger(tmp_path, "give_way")
    q = np.diag([1.0, 4.0, 9.0])
    for k in range(100):  # 100 Hz
        t = 0.01 * k
        log.state(t, [0.0, 6.5 + t, 2.0], [0.0, 1.0, 0.0], [0.0, 6.5, 2.0], [0.0, 1.0, 0.0])
        log.prediction(t, [{"center": [0.0, t, 2.0], "shape": q}])
    log.close()
    return tmp_path / "give_way.mcap"


def _messages(path):
    from mcap.reader import make_reader

    out: dict[str, tuple[str, list[dict]]] = {}
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            name, recs = out.setdefault(channel.topic, (schema.name, []))
            recs.append(json.loads(message.data))
    return out


def _descriptor(name: str):
    """Foxglove's own message descriptor of ``name`` (the SDK's protobuf schema)."""
    from foxglove import messages
    from google.protobuf import descriptor_pb2, descriptor_pool

    schema = getattr(messages, name.split(".")[1]).get_schema()
    files = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
    pool = descriptor_pool.DescriptorPool()
    for f in files.file:
        pool.Add(f)
    return pool.FindMessageTypeByName(name)


def _assert_fields_of(record: dict, desc, where: str) -> None:
    """Every key is a field of the Foxglove message (times are Foxglove's {sec, nsec})."""
    fields = {f.name: f for f in desc.fields}
    for key, value in record.items():
        assert key in fields, f"{where}.{key} is not a field of {desc.full_name}"
        sub = fields[key].message_type
        if sub is None or sub.full_name in ("google.protobuf.Timestamp",
                                           "google.protobuf.Duration"):
            if sub is not None:
                assert set(value) == {"sec", "nsec"}, f"{where}.{key}"
            continue
        for item in (value if isinstance(value, list) else [value]):
            _assert_fields_of(item, sub, f"{where}.{key}")


def test_foxglove_topics_are_written_beside_the_giveway_ones(tmp_path):
    pytest.importorskip("mcap")
    msgs = _messages(_log_one_second(tmp_path))
    assert len(msgs["/state"][1]) == 100 and len(msgs["/prediction"][1]) == 100
    name, poses = msgs["/foxglove/pose"]
    assert name == "foxglove.PoseInFrame" and len(poses) == 10
    assert poses[3]["timestamp"] == {"sec": 0, "nsec": 300_000_000}
    assert poses[3]["pose"]["position"] == {"x": 0.0, "y": pytest.approx(6.8), "z": 2.0}
    name, scenes = msgs["/foxglove/p_s"]
    assert name == "foxglove.SceneUpdate" and len(scenes) == 10
    (sphere,) = scenes[0]["entities"][0]["spheres"]
    assert [sphere["size"][k] for k in "xyz"] == pytest.approx([2.0, 4.0, 6.0])  # diameters
    # Our readers see the giveway topics unchanged and ignore the others.
    log = read_agent_log(tmp_path / "give_way.mcap")
    assert log.lost.complete and len(log.topics["/state"]) == 100


def test_foxglove_records_have_the_fields_of_foxgloves_own_schemas(tmp_path):
    pytest.importorskip("foxglove")
    pytest.importorskip("mcap")
    msgs = _messages(_log_one_second(tmp_path))
    for topic in ("/foxglove/pose", "/foxglove/p_s"):
        name, recs = msgs[topic]
        desc = _descriptor(name)
        for rec in recs:
            _assert_fields_of({k: v for k, v in rec.items() if k != "t"}, desc, topic)
