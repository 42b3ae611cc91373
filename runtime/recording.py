"""MCAP recording and replay of the runtime's wire traffic: the one MCAP module of the project.

Why MCAP: any MCAP reader (the `mcap` CLI, Foxglove, the Python library) opens the file without
tileloc installed, and `tileloc eval`, `tileloc replay` and the tests read it back here.

Layout of a file written by `McapWriter`:
- one channel per key (the key as given, e.g. `camera/image` or `tileloc/saturn/camera/image`),
  with a JSON schema (`jsonschema` encoding, from `msgspec.json.schema` of the key's
  `runtime.messages` type) and `json` message encoding. A JSON message's MCAP data *is* its wire
  payload, byte for byte.
- images (`application/x-tileloc-image` on the wire) go to a channel with the schema
  `foxglove.CompressedImage` (PNG, lossless by default; or JPEG) or `foxglove.RawImage` so a
  standard viewer shows them. The tileloc ImageHeader rides along in the extra field
  `tileloc_header`, so `read_mcap` rebuilds the exact wire payload (for PNG/raw).
- channel metadata `tileloc_encoding` holds the wire encoding, `tileloc_image_format` the image
  form; keys without a known message type are stored schemaless with their wire encoding.

File size: 640×480 mono8 at 30 fps is 9 MB/s raw, 5.4 GB for 600 s. PNG roughly halves that on a
noisy sim image; `image_every=N` keeps every Nth frame and `image_format="jpeg"` cuts another
order of magnitude (lossy: the replayed pixels are then not the recorded ones). Chunks are zstd
compressed, which shrinks the JSON channels ~10×.
"""

from __future__ import annotations

import base64
import json
import struct
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import IO, Any, Literal

import cv2
import msgspec
import numpy as np
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from tileloc.runtime import messages as m
from tileloc.runtime.cli import UserError
from tileloc.runtime.keys import PREFIX, message_type

ImageFormat = Literal["png", "jpeg", "raw"]

_IMAGE_SCHEMA_NAMES: dict[str, str] = {
    "png": "foxglove.CompressedImage",
    "jpeg": "foxglove.CompressedImage",
    "raw": "foxglove.RawImage",
}

_TIME_SCHEMA: dict[str, Any] = {
    "type": "object",
    "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}},
}

_COMPRESSED_IMAGE_SCHEMA: dict[str, Any] = {
    "title": "foxglove.CompressedImage",
    "type": "object",
    "properties": {
        "timestamp": _TIME_SCHEMA,
        "frame_id": {"type": "string"},
        "data": {"type": "string", "contentEncoding": "base64"},
        "format": {"type": "string"},
        "tileloc_header": {"type": "object", "description": "tileloc ImageHeader (wire form)"},
    },
}

_RAW_IMAGE_SCHEMA: dict[str, Any] = {
    "title": "foxglove.RawImage",
    "type": "object",
    "properties": {
        "timestamp": _TIME_SCHEMA,
        "frame_id": {"type": "string"},
        "width": {"type": "integer"},
        "height": {"type": "integer"},
        "encoding": {"type": "string"},
        "step": {"type": "integer"},
        "data": {"type": "string", "contentEncoding": "base64"},
        "tileloc_header": {"type": "object", "description": "tileloc ImageHeader (wire form)"},
    },
}


@dataclass(frozen=True, slots=True)
class Record:
    """One recorded message: the key as written, the wire payload and encoding, the log time."""

    key: str
    payload: bytes
    encoding: str
    log_time_ns: int


def key_path(key: str) -> str:
    """The key path (`camera/image`) of a path or a full key (`tileloc/<robot>/camera/image`)."""
    head = f"{PREFIX}/"
    if key.startswith(head):
        parts = key.split("/", 2)
        if len(parts) == 3:
            return parts[2]
    return key


def _type_of(key: str) -> type | None:
    try:
        return message_type(key_path(key))
    except KeyError:
        return None


def _split_image(payload: bytes | bytearray | memoryview) -> tuple[dict[str, Any], np.ndarray]:
    """(header dict, pixels) of an image wire payload, validated like the runtime does."""
    img = m.decode(payload, m.Image)
    return msgspec.to_builtins(img.header), img.pixels


class McapWriter:
    """Write wire payloads to an MCAP file, one channel per key.

    `image_every`: keep every Nth image per image channel (1: all, 0: none). `image_format`: png
    (lossless), jpeg (`jpeg_quality`, lossy, small) or raw. `compression`: chunk compression.
    Not thread-safe: call from one thread (the lockstep executor or a recorder node's loop).
    """

    def __init__(
        self,
        path: str | Path,
        *,
        image_every: int = 1,
        image_format: ImageFormat = "png",
        jpeg_quality: int = 90,
        png_level: int = 1,
        compression: Literal["zstd", "lz4", "none"] = "zstd",
        chunk_size: int = 4 * 1024 * 1024,
        metadata: dict[str, str] | None = None,
    ) -> None:
        if image_every < 0:
            raise ValueError(f"image_every must be >= 0, got {image_every}")
        if image_format not in _IMAGE_SCHEMA_NAMES:
            raise ValueError(
                f"image_format must be one of {sorted(_IMAGE_SCHEMA_NAMES)}, got {image_format!r}"
            )
        self.path = Path(path)
        self.image_every = image_every
        self.image_format: ImageFormat = image_format
        self._jpeg_quality = int(jpeg_quality)
        self._png_level = int(png_level)
        self._file: IO[bytes] = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}[
            compression
        ]
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=comp)
        self._writer.start(profile="", library="tileloc")
        if metadata:
            self._writer.add_metadata("tileloc", dict(metadata))
        self._channels: dict[str, int] = {}
        self._image_keys: set[str] = set()
        self._image_seen: dict[str, int] = {}
        self._seq: dict[str, int] = {}
        self._closed = False
        self.written = 0
        self.skipped_images = 0

    # -- channels ---------------------------------------------------------------------------
    def _channel(self, key: str, encoding: str) -> int:
        cid = self._channels.get(key)
        if cid is not None:
            return cid
        if encoding == m.IMAGE:
            schema = _RAW_IMAGE_SCHEMA if self.image_format == "raw" else _COMPRESSED_IMAGE_SCHEMA
            sid = self._writer.register_schema(
                name=_IMAGE_SCHEMA_NAMES[self.image_format],
                encoding="jsonschema",
                data=json.dumps(schema).encode(),
            )
            cid = self._writer.register_channel(
                topic=key,
                message_encoding="json",
                schema_id=sid,
                metadata={"tileloc_encoding": encoding, "tileloc_image_format": self.image_format},
            )
            self._image_keys.add(key)
        else:
            msg_type = _type_of(key)
            if encoding == m.JSON and msg_type is not None and msg_type is not m.Image:
                sid = self._writer.register_schema(
                    name=f"tileloc.{msg_type.__name__}",
                    encoding="jsonschema",
                    data=msgspec.json.encode(msgspec.json.schema(msg_type)),
                )
                cid = self._writer.register_channel(
                    topic=key, message_encoding="json", schema_id=sid, metadata={"tileloc_encoding": encoding}
                )
            else:
                cid = self._writer.register_channel(
                    topic=key,
                    message_encoding="json" if encoding == m.JSON else encoding,
                    schema_id=0,
                    metadata={"tileloc_encoding": encoding},
                )
        self._channels[key] = cid
        return cid

    # -- writing ----------------------------------------------------------------------------
    def write(
        self, key: str, payload: bytes | bytearray | memoryview, encoding: str, log_time_ns: int
    ) -> bool:
        """Record one wire message; False if it was an image skipped by `image_every`."""
        if self._closed:
            raise ValueError(f"McapWriter({self.path}) is closed")
        cid = self._channel(key, encoding)
        if key in self._image_keys:
            n = self._image_seen.get(key, 0)
            self._image_seen[key] = n + 1
            if self.image_every == 0 or n % self.image_every:
                self.skipped_images += 1
                return False
            data = self._image_message(payload)
        else:
            data = bytes(payload)
        seq = self._seq.get(key, 0)
        self._seq[key] = seq + 1
        t = int(log_time_ns)
        self._writer.add_message(channel_id=cid, log_time=t, data=data, publish_time=t, sequence=seq)
        self.written += 1
        return True

    def _image_message(self, payload: bytes | bytearray | memoryview) -> bytes:
        header, pixels = _split_image(payload)
        stamp_ns = int(header["stamp_ns"])
        stamp = {"sec": stamp_ns // 1_000_000_000, "nsec": stamp_ns % 1_000_000_000}
        if self.image_format == "raw":
            body: dict[str, Any] = {
                "timestamp": stamp,
                "frame_id": "camera",
                "width": int(pixels.shape[1]),
                "height": int(pixels.shape[0]),
                "encoding": "mono8",
                "step": int(pixels.shape[1]),
                "data": base64.b64encode(np.ascontiguousarray(pixels).tobytes()).decode("ascii"),
            }
        else:
            if self.image_format == "png":
                ok, buf = cv2.imencode(".png", pixels, [cv2.IMWRITE_PNG_COMPRESSION, self._png_level])
            else:
                ok, buf = cv2.imencode(".jpg", pixels, [cv2.IMWRITE_JPEG_QUALITY, self._jpeg_quality])
            if not ok:
                raise ValueError(f"could not encode a {pixels.shape} image as {self.image_format}")
            body = {
                "timestamp": stamp,
                "frame_id": "camera",
                "format": self.image_format,
                "data": base64.b64encode(buf.tobytes()).decode("ascii"),
            }
        body["tileloc_header"] = header
        return msgspec.json.encode(body)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.finish()
        finally:
            self._file.close()

    def __enter__(self) -> McapWriter:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


# -- reading --------------------------------------------------------------------------------
def _image_payload(data: bytes, fmt: str) -> bytes:
    body = msgspec.json.decode(data)
    header = m.decode(msgspec.json.encode(body["tileloc_header"]), m.ImageHeader)
    raw = base64.b64decode(body["data"])
    if fmt == "raw":
        pixels = np.frombuffer(raw, dtype=np.uint8).reshape(header.height, header.width)
    else:
        pixels = cv2.imdecode(np.frombuffer(raw, dtype=np.uint8), cv2.IMREAD_GRAYSCALE)
        if pixels is None:
            raise ValueError(f"could not decode a recorded {fmt} image")
    payload, _ = m.encode(m.Image(header, pixels))
    return payload


MCAP_MAGIC = b"\x89MCAP0\r\n"


class RecordingError(UserError, ValueError):
    """A file that is not a readable MCAP recording (wrong format, truncated, unreadable)."""


def check_mcap(path: str | Path) -> None:
    """Raise RecordingError, in one sentence, unless `path` starts like an MCAP file.

    Checked before a command connects or starts work, so `tileloc eval README.md` says what is
    wrong at once instead of failing deep in the reader.
    """
    try:
        with open(path, "rb") as f:
            head = f.read(len(MCAP_MAGIC))
    except OSError as exc:
        raise RecordingError(f"cannot read {path}: {exc.strerror or exc}") from None
    if head != MCAP_MAGIC:
        raise RecordingError(
            f"{path} is not an MCAP recording (it does not start with the MCAP magic bytes); "
            "`tileloc record` and `tileloc sim --record` write them"
        )


def read_mcap(path: str | Path, keys: set[str] | None = None, *, images: bool = True) -> Iterator[Record]:
    """The recorded messages in log-time order, as the runtime's wire payloads.

    `keys`: only these keys (as written); `images=False` skips image channels without decoding
    them (eval does not need pixels, and decoding PNG is the slow part of reading). A file that
    is not MCAP, or breaks off, raises RecordingError.
    """
    check_mcap(path)
    try:
        yield from _read_mcap(path, keys, images)
    except (McapError, struct.error, EOFError) as exc:
        raise RecordingError(f"{path}: damaged MCAP recording ({type(exc).__name__}: {exc})") from None


def _read_mcap(path: str | Path, keys: set[str] | None, images: bool) -> Iterator[Record]:
    with open(path, "rb") as f:
        reader = make_reader(f)
        image_fmt: dict[int, str] = {}
        summary = reader.get_summary()
        wanted_topics: list[str] | None = None
        if summary is not None:
            topics = []
            for ch in summary.channels.values():
                enc = ch.metadata.get("tileloc_encoding", ch.message_encoding)
                if enc == m.IMAGE and not images:
                    continue
                if keys is not None and ch.topic not in keys:
                    continue
                topics.append(ch.topic)
            wanted_topics = topics
        for _schema, channel, message in reader.iter_messages(topics=wanted_topics, log_time_order=True):
            enc = channel.metadata.get("tileloc_encoding", channel.message_encoding)
            if keys is not None and channel.topic not in keys:
                continue
            if enc == m.IMAGE:
                if not images:
                    continue
                fmt = image_fmt.get(channel.id)
                if fmt is None:
                    fmt = image_fmt[channel.id] = channel.metadata.get("tileloc_image_format", "png")
                payload = _image_payload(message.data, fmt)
            else:
                payload = bytes(message.data)
            yield Record(channel.topic, payload, enc, int(message.log_time))


# -- summary (`tileloc info`) --------------------------------------------------------------------
@dataclass
class KeyInfo:
    """One recorded key: how many messages, their total size (bytes of MCAP data), schema."""

    key: str
    schema: str
    encoding: str
    count: int = 0
    size_B: int = 0
    first_ns: int | None = None
    last_ns: int | None = None


@dataclass
class McapInfo:
    """What `tileloc info` shows of a recording, like `ros2 bag info`."""

    path: str
    file_size_B: int
    start_ns: int | None = None
    end_ns: int | None = None
    keys: dict[str, KeyInfo] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    summary_present: bool = True  # False: a file whose writer did not finish (read to its end)

    @property
    def duration_s(self) -> float:
        if self.start_ns is None or self.end_ns is None:
            return 0.0
        return (self.end_ns - self.start_ns) / 1e9

    @property
    def messages(self) -> int:
        return sum(k.count for k in self.keys.values())

    def rate_hz(self, key: str) -> float | None:
        """Messages per second over the key's own span (first to last message), as `ros2 bag
        info` would need: a 1 Hz key in a 3 s file is 1 Hz, not 3 messages / 3 s."""
        k = self.keys[key]
        if k.count < 2 or k.first_ns is None or k.last_ns is None or k.last_ns <= k.first_ns:
            return None
        return (k.count - 1) / ((k.last_ns - k.first_ns) / 1e9)


def inspect_mcap(path: str | Path, progress: Callable[[int, int | None], None] | None = None) -> McapInfo:
    """Read every message's size and time (not its content) into an McapInfo.

    `progress(messages_read, total_or_None)` is called as it goes (a large recording takes a while).
    """
    check_mcap(path)
    info = McapInfo(str(path), Path(path).stat().st_size)
    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            total = None
            if summary is None:
                info.summary_present = False
            else:
                if summary.statistics is not None:
                    total = summary.statistics.message_count
                for ch in summary.channels.values():
                    schema = summary.schemas.get(ch.schema_id)
                    enc = ch.metadata.get("tileloc_encoding", ch.message_encoding)
                    info.keys[ch.topic] = KeyInfo(ch.topic, schema.name if schema else "(none)", enc)
            for rec in reader.iter_metadata():
                info.metadata[rec.name] = dict(rec.metadata)
            n = 0
            for schema, channel, message in reader.iter_messages(log_time_order=False):
                k = info.keys.get(channel.topic)
                if k is None:
                    enc = channel.metadata.get("tileloc_encoding", channel.message_encoding)
                    k = info.keys[channel.topic] = KeyInfo(channel.topic, schema.name if schema else "(none)", enc)
                k.count += 1
                k.size_B += len(message.data)
                t = int(message.log_time)
                k.first_ns = t if k.first_ns is None else min(k.first_ns, t)
                k.last_ns = t if k.last_ns is None else max(k.last_ns, t)
                info.start_ns = t if info.start_ns is None else min(info.start_ns, t)
                info.end_ns = t if info.end_ns is None else max(info.end_ns, t)
                n += 1
                if progress is not None and n % 1000 == 0:
                    progress(n, total)
    except (McapError, struct.error, EOFError) as exc:
        raise RecordingError(f"{path}: damaged MCAP recording ({type(exc).__name__}: {exc})") from None
    return info
