"""MCAP round trip: what the runtime wrote comes back as the same wire payloads."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from tileloc.runtime import messages as m
from tileloc.runtime.recording import McapWriter, Record, key_path, read_mcap


def _image(seq: int, stamp_ns: int) -> bytes:
    rng = np.random.default_rng(seq)
    pixels = rng.integers(0, 256, size=(48, 64), dtype=np.uint8)
    payload, enc = m.encode(m.Image(m.ImageHeader(stamp_ns=stamp_ns, seq=seq, width=64, height=48), pixels))
    assert enc == m.IMAGE
    return payload


def _traffic() -> list[Record]:
    out: list[Record] = []
    for i in range(5):
        t = 1_000_000 * i
        est = m.Estimate(
            stamp_ns=t,
            seq=i,
            status="tracking",
            hypotheses=[m.Hypothesis(box=((0.0, 0.1), (1.0, 1.1), (0.2, 0.3)), support=3)],
            hull=((0.0, 0.1), (1.0, 1.1), (0.2, 0.3)),
            x_m=0.05,
            y_m=1.05,
            heading_rad=0.25,
            image_stamp_ns=t,
        )
        truth = m.Truth(stamp_ns=t, seq=i, x_m=0.04, y_m=1.02, heading_rad=0.26)
        for key, msg in (("state/estimate", est), ("tileloc/saturn/sim/truth", truth)):
            payload, enc = m.encode(msg)
            out.append(Record(key, payload, enc, t))
        out.append(Record("camera/image", _image(i, t), m.IMAGE, t))
    return out


@pytest.mark.parametrize("fmt", ["png", "raw"])
def test_round_trip_gives_back_wire_payloads(tmp_path: Path, fmt: str) -> None:
    path = tmp_path / "run.mcap"
    recs = _traffic()
    with McapWriter(path, image_format=fmt) as w:  # type: ignore[arg-type]
        for r in recs:
            w.write(r.key, r.payload, r.encoding, r.log_time_ns)
    back = list(read_mcap(path))
    key = lambda r: (r.log_time_ns, r.key)  # noqa: E731
    assert sorted(back, key=key) == sorted(recs, key=key)


def test_every_nth_image_and_skip_images(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    with McapWriter(path, image_every=2) as w:
        for r in _traffic():
            w.write(r.key, r.payload, r.encoding, r.log_time_ns)
    imgs = [r for r in read_mcap(path) if r.key == "camera/image"]
    assert [m.decode(r.payload, m.Image).seq for r in imgs] == [0, 2, 4]
    no_imgs = list(read_mcap(path, images=False))
    assert {r.key for r in no_imgs} == {"state/estimate", "tileloc/saturn/sim/truth"}
    only = list(read_mcap(path, keys={"state/estimate"}))
    assert len(only) == 5 and all(r.key == "state/estimate" for r in only)


def test_plain_mcap_reader_sees_schemas_and_viewer_image(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    with McapWriter(path) as w:
        for r in _traffic():
            w.write(r.key, r.payload, r.encoding, r.log_time_ns)
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        schemas = {
            summary.channels[c].topic: summary.schemas[summary.channels[c].schema_id].name
            for c in summary.channels
        }
        assert schemas == {
            "state/estimate": "tileloc.Estimate",
            "tileloc/saturn/sim/truth": "tileloc.Truth",
            "camera/image": "foxglove.CompressedImage",
        }
        for schema, _channel, message in reader.iter_messages(topics=["camera/image"]):
            assert schema is not None and schema.encoding == "jsonschema"
            body = json.loads(message.data)
            assert body["format"] == "png" and body["frame_id"] == "camera"
            break
        est_schema = json.loads(
            summary.schemas[
                next(c.schema_id for c in summary.channels.values() if c.topic == "state/estimate")
            ].data
        )
        assert "hypotheses" in json.dumps(est_schema)


def test_key_path() -> None:
    assert key_path("tileloc/saturn/camera/image") == "camera/image"
    assert key_path("camera/image") == "camera/image"


def test_bad_image_payload_is_refused(tmp_path: Path) -> None:
    with McapWriter(tmp_path / "x.mcap") as w, pytest.raises(m.DecodeError):
        w.write("camera/image", b"\x00\x00", m.IMAGE, 0)


def test_unknown_key_is_stored_schemaless(tmp_path: Path) -> None:
    path = tmp_path / "x.mcap"
    with McapWriter(path) as w:
        w.write("custom/thing", b'{"a":1}', m.JSON, 5)
        w.write("custom/blob", b"\x01\x02", "application/octet-stream", 6)
    assert list(read_mcap(path)) == [
        Record("custom/thing", b'{"a":1}', m.JSON, 5),
        Record("custom/blob", b"\x01\x02", "application/octet-stream", 6),
    ]
