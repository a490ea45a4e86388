"""``fusiond convert --foxglove`` and ``fusiond replay --out X.mcap --foxglove``: MCAP files every channel of which
has a schema and every message of which decodes with it (protobuf from the file's own descriptors, JSON)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

pytest.importorskip("foxglove")

from mcap.reader import make_reader  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO / "tools" / "replay" / "sample.mcap"


def decode_all(path: Path) -> dict:
    """topic -> list of decoded messages (protobuf objects or dicts), checking schema and encoding of each."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    classes: dict[int, object] = {}
    out: dict[str, list] = {}
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        for schema, channel, message in reader.iter_messages():
            assert schema is not None and schema.data, f"{channel.topic} has no schema"
            if channel.message_encoding == "protobuf":
                assert schema.encoding == "protobuf"
                cls = classes.get(schema.id)
                if cls is None:
                    fds = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
                    pool = descriptor_pool.DescriptorPool()
                    for f in fds.file:
                        pool.Add(f)
                    cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
                    classes[schema.id] = cls
                msg = cls.FromString(message.data)
            else:
                assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
                json.loads(schema.data)
                msg = json.loads(message.data)
            out.setdefault(channel.topic, []).append((schema.name, msg))
    return out


def test_converted_sample_has_a_schema_on_every_channel_and_every_message_decodes(tmp_path):
    from fusiond.cli import main

    out = tmp_path / "fox.mcap"
    assert main(["convert", str(SAMPLE), "--foxglove", str(out)]) == 0
    topics = decode_all(out)
    assert set(topics) == {"/scene", "/stylus/0/pose", "/stylus/0/sigma", "/stylus/0/stereo", "/stylus/0/dmp",
                           "/stylus/0/truth"}
    assert {n for n, _ in topics["/stylus/0/pose"]} == {"foxglove.PoseInFrame"}
    assert {n for n, _ in topics["/stylus/0/stereo"]} == {"foxglove.Point3InFrame"}
    assert {n for n, _ in topics["/scene"]} == {"foxglove.SceneUpdate"}
    assert len(topics["/stylus/0/stereo"]) == 100 and len(topics["/stylus/0/dmp"]) == 499
    assert len(topics["/stylus/0/truth"]) == 1000 and len(topics["/stylus/0/pose"]) > 900
    # the fused track follows the truth (metres in Foxglove): within a few mm on average
    pose = topics["/stylus/0/pose"][-1][1]
    truth = topics["/stylus/0/truth"][-1][1]
    assert abs(pose.pose.position.x - truth.pose.position.x) < 0.01
    assert pose.frame_id == "fusion"
    scene = topics["/scene"][-1][1]
    ids = [e.id for e in scene.entities]
    assert "workspace" in ids and "stylus/0" in ids
    sigma = topics["/stylus/0/sigma"][-1][1]
    assert sigma["ps_mm"] is not None and sigma["ps_mm"] >= 0


def test_replay_out_foxglove_writes_the_fused_track_with_schemas(tmp_path):
    from fusiond.cli import main

    out = tmp_path / "poses.mcap"
    assert main(["replay", str(SAMPLE), "--out", str(out), "--foxglove", "--no-progress"]) == 0
    topics = decode_all(out)
    assert {"/stylus/0/pose", "/stylus/0/sigma", "/scene"} == set(topics)
    assert len(topics["/stylus/0/pose"]) > 900
