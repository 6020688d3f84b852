"""``ros2 bag info`` for rosbag2 bags (MCAP or sqlite3), read with rosbags' AnyReader.

Usage (from the repo root)::

    python scripts/bag_info.py BAG [--verify] [--json]

``--verify`` reads and deserialises every message and checks the per-topic counts against the
bag's index (exit code 1 on a mismatch or an unreadable message). ``--json`` prints the same
facts as one JSON object. No ROS runtime is needed.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections import Counter
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.rosbag2 import ReaderError
from rosbags.typesys import Stores, get_typestore

TYPESTORE = Stores.ROS2_JAZZY  # for bags without embedded definitions


class BagInfoError(RuntimeError):
    """The bag cannot be opened."""


def _size(n_bytes: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n_bytes < 1024 or unit == "GiB":
            return f"{n_bytes:.1f} {unit}" if unit != "B" else f"{int(n_bytes)} B"
        n_bytes /= 1024
    return ""  # unreachable


def _stamp(t_ns: int) -> str:
    dt = datetime.fromtimestamp(t_ns // 1_000_000_000, tz=UTC)
    sec, nsec = divmod(t_ns, 1_000_000_000)
    return f"{dt:%b %d %Y %H:%M:%S}.{nsec:09d} ({sec}.{nsec:09d})"


def bag_facts(path: Path, verify: bool = False) -> dict[str, Any]:
    """What ``ros2 bag info`` shows, as a dict (times in ns since the epoch, UTC).

    Raises:
        BagInfoError: not a readable bag.
    """
    try:
        with AnyReader([path], default_typestore=get_typestore(TYPESTORE)) as reader:
            files = (
                sorted(p for p in path.iterdir() if p.name != "metadata.yaml") if path.is_dir() else [path]
            )
            topics: list[dict[str, Any]] = []
            for c in sorted(reader.connections, key=lambda c: c.topic):
                ext = c.ext
                topics.append(
                    {
                        "topic": c.topic,
                        "type": c.msgtype,
                        "count": c.msgcount,
                        "serialization_format": getattr(ext, "serialization_format", "cdr"),
                        "offered_qos_profiles": len(getattr(ext, "offered_qos_profiles", [])),
                    }
                )
            facts: dict[str, Any] = {
                "files": [f.name for f in files],
                "bag_size_bytes": sum(f.stat().st_size for f in files if f.is_file()),
                "storage_id": _storage_id(path, files),
                # AnyReader's end_time is one past the last message; ros2 bag info shows the last.
                "duration_ns": reader.end_time - 1 - reader.start_time if reader.message_count else 0,
                "start_ns": reader.start_time if reader.message_count else 0,
                "end_ns": reader.end_time - 1 if reader.message_count else 0,
                "messages": reader.message_count,
                "topics": topics,
            }
            if verify:
                facts["verify"] = _verify(reader, {t["topic"]: t["count"] for t in topics})
    except (AnyReaderError, ReaderError, OSError) as exc:
        raise BagInfoError(f"cannot read bag {path}: {exc}") from exc
    return facts


def _storage_id(path: Path, files: list[Path]) -> str:
    """``storage_identifier`` of metadata.yaml, else guessed from the file suffix."""
    meta = path / "metadata.yaml"
    if meta.is_file():
        import yaml

        info = (yaml.safe_load(meta.read_text()) or {}).get("rosbag2_bagfile_information", {})
        if "storage_identifier" in info:
            return str(info["storage_identifier"])
    suffixes = {f.suffix for f in files}
    return next(
        (
            sid
            for suf, sid in ((".mcap", "mcap"), (".db3", "sqlite3"), (".bag", "rosbag1"))
            if suf in suffixes
        ),
        "unknown",
    )


def _verify(reader: AnyReader, indexed: dict[str, int]) -> dict[str, Any]:
    read: Counter[str] = Counter()
    errors: list[str] = []
    for conn, _t, raw in reader.messages():
        try:
            reader.deserialize(raw, conn.msgtype)
        except Exception as exc:  # noqa: BLE001 - any deserialisation failure is a finding
            if len(errors) < 5:
                errors.append(f"{conn.topic}: {exc}")
        read[conn.topic] += 1
    mismatches = {
        t: {"indexed": n, "read": read.get(t, 0)} for t, n in indexed.items() if read.get(t, 0) != n
    }
    return {
        "ok": not mismatches and not errors,
        "read": dict(read),
        "mismatches": mismatches,
        "errors": errors,
    }


def format_facts(f: dict[str, Any]) -> str:
    """The ``ros2 bag info`` layout."""
    lines = [
        f"Files:             {', '.join(f['files'])}",
        f"Bag size:          {_size(f['bag_size_bytes'])}",
        f"Storage id:        {f['storage_id']}",
        f"Duration:          {f['duration_ns'] / 1e9:.9f}s",
        f"Start:             {_stamp(f['start_ns'])}",
        f"End:               {_stamp(f['end_ns'])}",
        f"Messages:          {f['messages']}",
    ]
    width_t = max([len(t["topic"]) for t in f["topics"]] + [1])
    width_y = max([len(t["type"]) for t in f["topics"]] + [1])
    for i, t in enumerate(f["topics"]):
        head = "Topic information: " if i == 0 else " " * 19
        lines.append(
            f"{head}Topic: {t['topic']:<{width_t}} | Type: {t['type']:<{width_y}} | "
            f"Count: {t['count']} | Serialization Format: {t['serialization_format']}"
        )
    if not f["topics"]:
        lines.append("Topic information:")
    if "verify" in f:
        v = f["verify"]
        lines.append(
            f"Verify:            {'ok: every message read and deserialised' if v['ok'] else 'FAILED'}"
        )
        for topic, m in v["mismatches"].items():
            lines.append(f"                   {topic}: indexed {m['indexed']}, read {m['read']}")
        for err in v["errors"]:
            lines.append(f"                   {err}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="bag_info.py", description=__doc__.split("\n\n")[0])
    parser.add_argument("bag", type=Path, help="bag directory (or .mcap/.db3/.bag file)")
    parser.add_argument("--verify", action="store_true", help="read every message and check the counts")
    parser.add_argument("--json", action="store_true", help="print JSON instead of the table")
    args = parser.parse_args(argv)
    try:
        facts = bag_facts(args.bag, verify=args.verify)
    except BagInfoError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    try:
        print(json.dumps(facts, indent=2) if args.json else format_facts(facts), flush=True)
    except BrokenPipeError:  # e.g. piped into head
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    return 0 if facts.get("verify", {"ok": True})["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
