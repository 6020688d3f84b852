"""Turn the bag of a killed recorder (SIGKILL, power cut) into a valid rosbag2 bag.

Usage (from the repo root)::

    python scripts/bag_recover.py DIR [--force]

A recorder that dies without closing its bag leaves ``DIR/<name>.mcap`` without summary,
index or footer (possibly ending in a half-written or zero-filled record) and no
``metadata.yaml``; readers refuse it. ``scripts/record.py`` writes its MCAP in chunks closed
and flushed at least every 0.5 s and keeps ``DIR/recording.json`` (topics, types, offered QoS,
type hashes) up to date, so everything but the last chunk can be read back.

This script reads the MCAP record by record, keeps every complete chunk (and unchunked record)
up to the first truncated, zero or otherwise invalid one, and rewrites them with ``rosbags``
into a new, indexed and closed ``DIR/<name>.mcap`` plus ``metadata.yaml`` (version 9, message
counts, topics with type, offered QoS and ``type_description_hash``), exactly as a recorder
that stopped normally would have. The original file is kept as ``<name>.mcap.broken`` (an
earlier metadata.yaml as ``metadata.yaml.broken``). Topics listed in ``recording.json`` that
have no message in the readable part are still listed, with count 0.

Exit codes: 0 recovered (or DIR is a valid bag already: left untouched); 1 nothing could be
written; 2 DIR is not a bag (no .mcap, metadata.yaml or recording.json), holds more than one
.mcap, is not MCAP, or a recorder is still writing it (``--force`` recovers anyway). No ROS
runtime is needed.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import struct
import sys
import zlib
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml
from rosbags.rosbag2 import Reader, ReaderError, StoragePlugin, Writer
from rosbags.rosbag2.metadata import parse_qos
from rosbags.typesys import Stores, get_typestore

MAGIC = b"\x89MCAP0\r\n"
SIDECAR = "recording.json"  # written by scripts/record.py while it records
TYPESTORE = Stores.ROS2_JAZZY
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
OP_DATA_END = 0x0F
MAX_OPCODE = 0x0F  # 0x10..0x7F reserved, 0x80.. user records (skipped)
EXIT_OK, EXIT_FAILED, EXIT_NOT_A_BAG = 0, 1, 2
_U16, _U32, _U64 = struct.Struct("<H"), struct.Struct("<I"), struct.Struct("<Q")


class NotABag(Exception):
    """DIR is not something this script recovers (exit 2)."""


class RecoverError(Exception):
    """The recovery failed (exit 1)."""


@dataclass
class Schema:
    id: int
    name: str
    encoding: str
    data: bytes


@dataclass
class Channel:
    id: int
    schema_id: int
    topic: str
    message_encoding: str
    metadata: dict[str, str]


@dataclass
class Message:
    channel_id: int
    log_time: int
    data: bytes


class _Body:
    """Little-endian reads from a record body; ``struct.error``/IndexError on overrun."""

    def __init__(self, data: bytes | memoryview) -> None:
        self.data = memoryview(data)
        self.off = 0

    def u16(self) -> int:
        (v,) = _U16.unpack_from(self.data, self.off)
        self.off += 2
        return int(v)

    def u32(self) -> int:
        (v,) = _U32.unpack_from(self.data, self.off)
        self.off += 4
        return int(v)

    def u64(self) -> int:
        (v,) = _U64.unpack_from(self.data, self.off)
        self.off += 8
        return int(v)

    def raw(self, n: int) -> bytes:
        if n < 0 or self.off + n > len(self.data):
            raise struct.error(f"{n} bytes at {self.off} run past the record ({len(self.data)} bytes)")
        out = bytes(self.data[self.off : self.off + n])
        self.off += n
        return out

    def string(self) -> str:
        return self.raw(self.u32()).decode("utf-8")

    def rest(self) -> bytes:
        return self.raw(len(self.data) - self.off)


def _decompressor(name: str) -> Callable[[bytes], bytes] | None:
    if name == "":
        return lambda b: b
    if name == "zstd":
        try:
            from backports import zstd  # type: ignore[import-not-found,unused-ignore]
        except ImportError:  # Python 3.14
            from compression import zstd  # type: ignore[import-not-found,no-redef,unused-ignore]
        return lambda b: bytes(zstd.decompress(b))
    if name == "lz4":
        try:
            import lz4.frame  # type: ignore[import-untyped,import-not-found,unused-ignore]
        except ImportError:
            return None
        return lambda b: bytes(lz4.frame.decompress(b))
    return None


def _parse(op: int, body: bytes | memoryview) -> Schema | Channel | Message | None:
    b = _Body(body)
    if op == OP_SCHEMA:
        return Schema(b.u16(), b.string(), b.string(), b.raw(b.u32()))
    if op == OP_CHANNEL:
        cid, sid, topic, enc = b.u16(), b.u16(), b.string(), b.string()
        meta_end = b.u32() + b.off
        meta = {}
        while b.off < meta_end:
            key = b.string()
            meta[key] = b.string()
        if b.off != meta_end:
            raise struct.error("channel metadata overruns its length")
        return Channel(cid, sid, topic, enc, meta)
    if op == OP_MESSAGE:
        cid, _seq, log_time, _pub = b.u16(), b.u32(), b.u64(), b.u64()
        return Message(cid, log_time, b.rest())
    return None


def _records(data: bytes | memoryview) -> Iterator[tuple[int, memoryview]]:
    """Records of a complete byte string (a chunk's contents); raises on any malformed one."""
    view = memoryview(data)
    off = 0
    while off < len(view):
        if off + 9 > len(view):
            raise struct.error(f"record header cut at {off}")
        op = view[off]
        (length,) = _U64.unpack_from(view, off + 1)
        if op == 0 or op > MAX_OPCODE and op < 0x80 or off + 9 + length > len(view):
            raise struct.error(f"invalid record (opcode {op:#x}, length {length}) at {off}")
        yield op, view[off + 9 : off + 9 + length]
        off += 9 + length


@dataclass
class Scan:
    """What was read of an MCAP file (filled in while iterating :meth:`items`).

    Attributes:
        good_bytes: the file is readable up to this offset.
        stop: why reading stopped.
        complete: a DataEnd or Footer record was reached (the file was closed).
    """

    path: Path
    size: int = 0
    good_bytes: int = 0
    chunks: int = 0
    messages: int = 0
    stop: str = ""
    complete: bool = False
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)

    def items(self) -> Iterator[Schema | Channel | Message]:
        """Every schema, channel and message of the readable part, in file order."""
        with self.path.open("rb") as f:
            self.size = os.fstat(f.fileno()).st_size
            if f.read(len(MAGIC)) != MAGIC:
                self.stop = "no MCAP magic at the start (empty file or not MCAP)"
                return
            off = len(MAGIC)
            self.good_bytes = off
            while True:
                head = f.read(9)
                if len(head) < 9:
                    self.stop = "end of file" if not head else f"record header cut at byte {off}"
                    return
                op = head[0]
                (length,) = _U64.unpack_from(head, 1)
                if op == 0 or op > MAX_OPCODE and op < 0x80:
                    self.stop = f"invalid record (opcode {op:#x}) at byte {off}: zero-filled or corrupt"
                    return
                if off + 9 + length > self.size:
                    self.stop = f"record (opcode {op:#x}) at byte {off} cut: {length} bytes announced, " \
                                f"{self.size - off - 9} present"
                    return
                body = f.read(length)
                try:
                    parsed = list(self._chunk(body)) if op == OP_CHUNK else [_parse(op, body)]
                except (struct.error, UnicodeDecodeError, ValueError, zlib.error) as exc:
                    self.stop = f"unreadable record (opcode {op:#x}) at byte {off}: {exc}"
                    return
                off += 9 + length
                self.good_bytes = off
                if op == OP_CHUNK:
                    self.chunks += 1
                for item in parsed:
                    if isinstance(item, Schema):
                        self.schemas.setdefault(item.id, item)
                    elif isinstance(item, Channel):
                        self.channels.setdefault(item.id, item)
                    elif isinstance(item, Message):
                        self.messages += 1
                    if item is not None:
                        yield item
                if op in (OP_DATA_END, OP_FOOTER):
                    self.complete = True
                    self.stop = "end of the data section (the file was closed)"
                    return

    @staticmethod
    def _chunk(body: bytes) -> Iterator[Schema | Channel | Message | None]:
        b = _Body(body)
        _start, _end, size, crc = b.u64(), b.u64(), b.u64(), b.u32()
        compression = b.string()
        records = b.raw(b.u64())
        decompress = _decompressor(compression)
        if decompress is None:
            raise ValueError(f"chunk compression {compression!r} not supported")
        data = decompress(records)
        if len(data) != size:
            raise ValueError(f"chunk holds {len(data)} bytes, {size} announced")
        if crc and zlib.crc32(data) != crc:
            raise ValueError("chunk CRC mismatch")
        for op, rec in _records(data):
            yield _parse(op, rec)


def valid_bag(path: Path) -> tuple[bool, str]:
    """Whether rosbags opens the bag and every MCAP file has its summary (and why not)."""
    if not (path / "metadata.yaml").is_file():
        return False, "no metadata.yaml"
    try:
        with Reader(path) as reader:  # reads every storage file's summary
            n = reader.message_count
        info = yaml.safe_load((path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        files = [path / str(p) for p in info["relative_file_paths"]]
    except (ReaderError, OSError, KeyError, TypeError, ValueError, yaml.YAMLError) as exc:
        return False, f"rosbags cannot open it: {exc}"
    for f in files:
        if f.suffix == ".mcap":
            with f.open("rb") as fh:
                fh.seek(-len(MAGIC), os.SEEK_END)
                if fh.read() != MAGIC:
                    return False, f"{f.name} has no footer"
    return True, f"{n} messages"


def _recorder_alive(sidecar: dict[str, Any]) -> int | None:
    pid = sidecar.get("pid")
    if not isinstance(pid, int) or pid == os.getpid():
        return None
    try:
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return None
    return pid if b"record.py" in cmdline else None


def _free(path: Path) -> Path:
    """``path``, or ``path.1``, ``path.2``, ... whichever does not exist."""
    k, out = 0, path
    while out.exists():
        k += 1
        out = path.with_name(f"{path.name}.{k}")
    return out


@dataclass
class Result:
    scan: Scan
    counts: Counter[str]
    topics: dict[str, str]
    start_ns: int
    end_ns: int
    mcap: Path
    kept: Path


def recover(path: Path, force: bool = False) -> Result | None:
    """Recover the bag in ``path``; None if it is valid already.

    Raises:
        NotABag: see the module doc (exit 2).
        RecoverError: nothing could be written.
    """
    if not path.is_dir():
        raise NotABag(f"{path} is not a directory (a rosbag2 bag is a directory)")
    mcaps = sorted(p for p in path.iterdir() if p.suffix == ".mcap" and p.is_file())
    sidecar_path = path / SIDECAR
    has_meta = (path / "metadata.yaml").is_file()
    why = "no metadata.yaml"
    if not mcaps and not sidecar_path.is_file() and not has_meta:
        raise NotABag(f"{path} is not a bag: no metadata.yaml, no .mcap file, no {SIDECAR}")
    if has_meta:
        ok, why = valid_bag(path)
        if ok:
            return None
    if not mcaps:
        if any(p.suffix == ".db3" for p in path.iterdir()):
            raise NotABag(f"{path} is an sqlite3 bag ({why}); only MCAP bags can be recovered")
        raise NotABag(f"{path} has no .mcap file to recover")
    if len(mcaps) > 1:
        raise NotABag(f"{path} holds {len(mcaps)} .mcap files ({', '.join(p.name for p in mcaps)}); "
                      "recover them one by one in their own directories")
    sidecar: dict[str, Any] = {}
    if sidecar_path.is_file():
        try:
            sidecar = json.loads(sidecar_path.read_text())
        except (ValueError, OSError) as exc:
            print(f"warning: {SIDECAR} unreadable ({exc}); using the MCAP's own records", file=sys.stderr)
    if (pid := _recorder_alive(sidecar)) is not None and not force:
        raise NotABag(f"a recorder (pid {pid}) is still writing {path}; stop it first (or use --force)")
    src = mcaps[0]
    with src.open("rb") as f:
        if f.read(len(MAGIC)) not in (MAGIC, MAGIC[: os.fstat(f.fileno()).st_size]):
            raise NotABag(f"{src} is not an MCAP file")

    side_topics = {t["name"]: t for t in sidecar.get("topics", []) if isinstance(t, dict) and "name" in t}
    typestore = get_typestore(TYPESTORE)
    tmp_root = path / ".recover.tmp"
    if tmp_root.exists():
        shutil.rmtree(tmp_root)
    tmp_root.mkdir()
    stem = src.stem
    writer = Writer(tmp_root / stem, version=9, storage_plugin=StoragePlugin.MCAP)
    writer.set_custom_data("recovered_by", "scripts/bag_recover.py")
    writer.open()
    conns: dict[int, Any] = {}  # by channel id
    by_topic: dict[str, Any] = {}
    topics: dict[str, str] = {}
    counts: Counter[str] = Counter()
    start_ns, end_ns = 2**63 - 1, 0
    scan = Scan(src)

    def connect(topic: str, msgtype: str, msgdef: str | None, encoding: str, qos_text: Any) -> Any:
        side = side_topics.get(topic, {})
        rihs01 = side.get("type_description_hash") if side.get("type") == msgtype else None
        if not rihs01:
            try:
                rihs01 = typestore.hash_rihs01(msgtype)
            except KeyError:  # not in the typestore: from the definition
                from rosbags.typesys import get_types_from_msg

                assert msgdef is not None
                typestore.register(get_types_from_msg(msgdef, msgtype))
                rihs01 = typestore.hash_rihs01(msgtype)
        if msgdef is None:
            msgdef, _ = typestore.generate_msgdef(msgtype, ros_version=2)
        qos = parse_qos(qos_text) if qos_text else parse_qos(side.get("offered_qos_profiles") or [])
        topics[topic] = msgtype
        by_topic[topic] = writer.add_connection(topic, msgtype, msgdef=msgdef, rihs01=rihs01,
                                                serialization_format=encoding or "cdr",
                                                offered_qos_profiles=qos)
        return by_topic[topic]

    try:
        for item in scan.items():
            if isinstance(item, Message):
                conn = conns.get(item.channel_id)
                if conn is None:
                    continue  # a channel never defined in the readable part
                writer.write(conn, item.log_time, item.data)
                counts[conn.topic] += 1
                start_ns, end_ns = min(start_ns, item.log_time), max(end_ns, item.log_time)
            elif isinstance(item, Channel) and item.id not in conns:
                schema = scan.schemas.get(item.schema_id)
                if schema is None:
                    continue
                if item.topic in topics:  # a second channel of a topic: same connection if same type
                    if topics[item.topic] == schema.name:
                        conns[item.id] = by_topic[item.topic]
                    continue
                conns[item.id] = connect(item.topic, schema.name, schema.data.decode("utf-8"),
                                         item.message_encoding, item.metadata.get("offered_qos_profiles"))
        for name, side in side_topics.items():  # subscribed, but no message reached the disk
            if name not in topics and isinstance(side.get("type"), str):
                connect(name, side["type"], None, side.get("serialization_format", "cdr"), None)
        writer.close()
    except Exception as exc:
        shutil.rmtree(tmp_root, ignore_errors=True)
        raise RecoverError(f"cannot write the recovered bag: {exc!r}") from exc

    new_mcap = tmp_root / stem / f"{stem}.mcap"
    kept = _free(src.with_name(src.name + ".broken"))
    src.rename(kept)
    new_mcap.rename(path / src.name)
    if has_meta:
        (path / "metadata.yaml").rename(_free(path / "metadata.yaml.broken"))
    (tmp_root / stem / "metadata.yaml").rename(path / "metadata.yaml")  # last: the bag is complete
    shutil.rmtree(tmp_root, ignore_errors=True)
    return Result(scan, counts, topics, start_ns, end_ns, path / src.name, kept)


def _clock(t_ns: int) -> str:
    import datetime

    dt = datetime.datetime.fromtimestamp(t_ns / 1e9, tz=datetime.UTC)
    return f"{dt:%H:%M:%S}.{(t_ns // 1_000_000) % 1000:03d}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="bag_recover.py", description=__doc__.split("\n\n")[0])
    parser.add_argument("bag", type=Path, help="bag directory left by a killed recorder")
    parser.add_argument("--force", action="store_true", help="recover even if its recorder still runs")
    args = parser.parse_args(argv)
    try:
        res = recover(args.bag, force=args.force)
    except NotABag as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_NOT_A_BAG
    except (RecoverError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_FAILED
    if res is None:
        print(f"{args.bag} is a valid bag already ({valid_bag(args.bag)[1]}); left untouched")
        return EXIT_OK
    s = res.scan
    total = sum(res.counts.values())
    print(f"read {s.path.name}: {s.good_bytes} of {s.size} bytes readable ({s.chunks} chunks, "
          f"{s.messages} messages); stopped at: {s.stop}")
    span = f", {_clock(res.start_ns)} .. {_clock(res.end_ns)} UTC" if total else ""
    print(f"wrote {res.mcap} (indexed, closed) and metadata.yaml: {total} messages, "
          f"{len(res.topics)} topics{span}")
    width = max([len(t) for t in res.topics] + [5])
    for topic in sorted(res.topics):
        print(f"  {topic:<{width}}  {res.topics[topic]:<40} {res.counts[topic]:>8}")
    print(f"the original is kept as {res.kept}")
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
