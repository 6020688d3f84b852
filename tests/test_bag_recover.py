"""Crash-safe recording and lossless recording under CPU load (scripts/record.py, scripts/bag_recover.py).

Process tests run ``purpose_tools.demo_publisher`` and the recorder on loopback DDS in domains of
their own (97: SIGKILL and recovery, 98: recording under a CPU hog). The others are ROS-free:
they write a bag with the recorder's own writer thread and snapshot its file as a kill would
leave it.
"""

from __future__ import annotations

import hashlib
import json
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from _child_lines import ChildLines
from _child_lines import stop_child as _stop
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_typestore

from purpose_ros import localhost

REPO = Path(__file__).resolve().parents[1]
SCRIPTS = REPO / "scripts"
PY = sys.executable
KILL_DOMAIN = 97
HOG_DOMAIN = 98
TS = get_typestore(Stores.ROS2_JAZZY)
N_HOGGED = 4000  # joint states published at 1 kHz while two busy loops compete for the 2 cores
# The hogs and the publisher run at nice -5 (the recorder at 0), standing in for the real-time
# loops that take precedence over the recorder. Measured (load 9 from other jobs): the previous,
# executor-based recorder lost 2588 of 4990 joint states (52 %) like this; this one loses none.
# Without the right to lower niceness, nice only warns and the load is milder.
HOG_NICE = ["nice", "-n", "-5"]


def _start(args: list[str], domain: int, nice: list[str] | None = None) -> tuple[subprocess.Popen[str], ChildLines]:
    proc = subprocess.Popen(
        [*(nice or []), PY, *args], cwd=REPO, env=localhost.child_env(domain_id=domain),
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    return proc, ChildLines(proc)


def _tool(script: str, *args: str, timeout_s: float = 60.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([PY, str(SCRIPTS / script), *args], cwd=REPO, capture_output=True, text=True,
                          env=localhost.child_env(domain_id=KILL_DOMAIN), timeout=timeout_s)


def _digest(path: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(path.iterdir()) if p.is_file()}


def _joint_states(bag: Path) -> tuple[list[float], list[int]]:
    """effort[0] (the demo's message counter) and header stamps (ns) of the recorded joint states."""
    effort, stamps = [], []
    with AnyReader([bag], default_typestore=TS) as reader:
        conns = [c for c in reader.connections if c.topic == "/joint_states"]
        for conn, _t, data in reader.messages(connections=conns):
            msg: Any = reader.deserialize(data, conn.msgtype)
            effort.append(msg.effort[0])
            stamps.append(msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec)
    return effort, stamps


def _mcap_library_counts(mcap_file: Path) -> dict[str, int]:
    """Messages per topic as the ``mcap`` library reads and ``mcap_ros2`` decodes them."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    counts: dict[str, int] = {}
    with mcap_file.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_summary() is not None  # indexed and closed
        for _schema, channel, _message, decoded in reader.iter_decoded_messages():
            assert decoded is not None
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
    return counts


def _clean_shm_after_kill() -> None:
    """SIGKILL leaves Fast DDS segments behind; ``fastdds shm clean`` removes only unused ones."""
    fastdds = Path(PY).with_name("fastdds")
    if fastdds.exists():
        subprocess.run([str(fastdds), "shm", "clean"], capture_output=True, timeout=30, check=False)


@pytest.mark.graph
def test_sigkilled_recorder_leaves_a_bag_that_bag_recover_makes_whole(tmp_path: Path) -> None:
    bag = tmp_path / "bag"
    pub, pub_out = _start(["-m", "purpose_tools.demo_publisher", "--wait-subscriber"], KILL_DOMAIN)
    rec = None
    try:
        pub_out.wait_for("ready", 20.0)
        rec, rec_out = _start([str(SCRIPTS / "record.py"), "--out", str(bag), "--rt-priority", "5"], KILL_DOMAIN)
        rec_out.wait_for("recording /joint_states", 20.0)
        time.sleep(3.0)
        rec.kill()  # SIGKILL: no chance to close the bag
        t_kill = time.time_ns()
        pub.send_signal(signal.SIGUSR1)  # the publisher's count at the kill
        published = int(pub_out.wait_for("count /joint_states", 5.0).split()[-1])
        rec.wait(timeout=5.0)
        rec_report = rec_out.rest()
    finally:
        if rec is not None and rec.poll() is None:
            rec.kill()
            rec.wait()
        code = _stop(pub)
        assert code == 0, f"the demo publisher exited {code}:\n{pub_out.rest()}"
        _clean_shm_after_kill()
    assert "SCHED_FIFO" in rec_report  # the polling thread asked for its priority (granted or refused)

    # What the kill left: no metadata.yaml, an MCAP without summary; nothing opens it.
    assert not (bag / "metadata.yaml").exists() and (bag / "recording.json").exists()
    with pytest.raises(Exception, match="metadata"):
        Reader(bag).open()

    res = _tool("bag_recover.py", str(bag))
    assert res.returncode == 0, res.stdout + res.stderr
    assert (bag / "bag.mcap.broken").exists()  # the original is kept

    info = _tool("bag_info.py", str(bag), "--verify", "--json")
    assert info.returncode == 0, info.stdout + info.stderr
    facts = json.loads(info.stdout)
    by_topic = {t["topic"]: t for t in facts["topics"]}
    assert facts["verify"]["ok"] and facts["storage_id"] == "mcap"
    n = by_topic["/joint_states"]["count"]
    # A contiguous prefix of what was published: 0, 1, ..., n-1, 1 ms apart ...
    effort, stamps = _joint_states(bag)
    np.testing.assert_array_equal(effort, np.arange(n, dtype=float))
    assert np.all(np.diff(stamps) == 1_000_000)
    # ... missing at most the last ~second before the kill (chunks are flushed every 0.5 s; the
    # count is read up to 0.1 s after the kill).
    assert n > 1500 and published - 1100 <= n <= published, (n, published)
    assert stamps[-1] >= t_kill - 1_200_000_000
    assert by_topic["/demo/trajectory"]["count"] == 1  # the latched message of the first chunk
    assert by_topic["/sea/diagnostics"]["count"] >= n // 10 - 60

    # metadata.yaml as the recorder writes it: version 9, counts, QoS, type hashes
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["version"] == 9 and meta["storage_identifier"] == "mcap"
    assert meta["message_count"] == facts["messages"]
    entries = {e["topic_metadata"]["name"]: e for e in meta["topics_with_message_count"]}
    js = entries["/joint_states"]
    assert js["message_count"] == n
    assert js["topic_metadata"]["type_description_hash"] == TS.hash_rihs01("sensor_msgs/msg/JointState")
    assert js["topic_metadata"]["offered_qos_profiles"][0]["reliability"] == "reliable"
    assert entries["/demo/trajectory"]["topic_metadata"]["offered_qos_profiles"][0]["durability"] == (
        "transient_local"
    )
    with Reader(bag) as reader:  # rosbags' own rosbag2 reader
        assert reader.message_count == facts["messages"]
    assert _mcap_library_counts(bag / "bag.mcap")["/joint_states"] == n

    # A valid bag passes through untouched.
    before = _digest(bag)
    again = _tool("bag_recover.py", str(bag))
    assert again.returncode == 0 and "valid bag already" in again.stdout
    assert _digest(bag) == before


def _chunked_recording(src: Path, out: Path, snapshot: Path) -> dict[str, int]:
    """Write ``src``'s messages with the recorder's writer thread; copy its files mid-recording.

    The copy is what a SIGKILL would leave once every message was handed over and flushed (the
    writer flushes every 50 ms here); the writer is then closed normally.
    """
    from purpose_tools import record

    counts: dict[str, int] = {}
    bag = record.BagWriter(out, chunk_period_s=0.05)
    bag.start()
    with AnyReader([src], default_typestore=TS) as reader:
        for conn in reader.connections:
            bag.add_topic(conn.topic, conn.msgtype, [], conn.msgtype == "sensor_msgs/msg/JointState")
        batch = []
        for conn, t_ns, data in reader.messages():
            batch.append((conn.topic, t_ns, bytes(data)))
            counts[conn.topic] = counts.get(conn.topic, 0) + 1
            if len(batch) == 100:  # as the polling thread would, spread over several chunk periods
                bag.put_batch(batch)
                batch = []
                time.sleep(0.01)
        bag.put_batch(batch)
    time.sleep(0.5)  # several flush periods
    snapshot.mkdir()
    for f in out.iterdir():
        shutil.copyfile(f, snapshot / f.name)
    bag.finish()
    assert bag.error is None and bag.flushes >= 4
    return counts


def test_recovered_bag_of_a_power_cut_reads_in_analyze_bag(tmp_path: Path) -> None:
    from test_tools_analysis import write_bag

    src = tmp_path / "src"
    write_bag(src)
    crashed = tmp_path / "crashed"
    counts = _chunked_recording(src, tmp_path / "rec", crashed)
    mcap = next(crashed.glob("*.mcap"))
    assert not (crashed / "metadata.yaml").exists() and (crashed / "recording.json").exists()
    with mcap.open("ab") as f:  # a power cut: the file system extended the file, the data never came
        f.write(bytes(8192))

    res = _tool("bag_recover.py", str(crashed))
    assert res.returncode == 0, res.stdout + res.stderr
    assert "zero-filled" in res.stdout
    facts = json.loads(_tool("bag_info.py", str(crashed), "--verify", "--json").stdout)
    assert facts["verify"]["ok"]
    assert {t["topic"]: t["count"] for t in facts["topics"]} == counts  # every flushed message
    ana = _tool("analyze_bag.py", str(crashed), "--json", str(tmp_path / "metrics.json"))
    assert ana.returncode == 0, ana.stdout + ana.stderr
    assert json.loads((tmp_path / "metrics.json").read_text())  # the metrics came out


def test_bag_cut_in_the_middle_of_a_chunk_keeps_the_chunks_before(tmp_path: Path) -> None:
    from test_tools_analysis import write_bag

    src = tmp_path / "src"
    write_bag(src)
    crashed = tmp_path / "crashed"
    counts = _chunked_recording(src, tmp_path / "rec", crashed)
    mcap = next(crashed.glob("*.mcap"))
    data = mcap.read_bytes()
    mcap.write_bytes(data[: len(data) // 2])  # a chunk record in the middle is cut
    res = _tool("bag_recover.py", str(crashed))
    assert res.returncode == 0, res.stdout + res.stderr
    assert "cut" in res.stdout
    _, stamps = _joint_states(crashed)
    _, source = _joint_states(src)
    assert 0 < len(stamps) < counts["/joint_states"]
    assert stamps == source[: len(stamps)]  # a contiguous prefix


def test_not_a_bag_is_refused_with_exit_2(tmp_path: Path) -> None:
    (tmp_path / "notes.txt").write_text("hello")
    res = _tool("bag_recover.py", str(tmp_path))
    assert res.returncode == 2 and "not a bag" in res.stderr
    assert _tool("bag_recover.py", str(tmp_path / "missing")).returncode == 2
    (tmp_path / "x.mcap").write_text("not an mcap at all")
    res = _tool("bag_recover.py", str(tmp_path))
    assert res.returncode == 2 and "not an MCAP file" in res.stderr
    assert _digest(tmp_path) == {  # untouched
        "notes.txt": hashlib.sha256(b"hello").hexdigest(),
        "x.mcap": hashlib.sha256(b"not an mcap at all").hexdigest(),
    }


def test_counter_check_ignores_reports_outside_the_recorded_stream() -> None:
    from purpose_tools import bag_loss as loss

    stamps = [1_000_000_000 + k * 1_000_000 for k in range(100, 900)]  # states 100..899 recorded
    # Reports every 10 states from state 0 on: those before state 100 came while the stream's
    # subscription was still matching, those after 899 once it had gone.
    reports = [((1_000_000_000 + k * 1_000_000) * 1e-9, {"steps": k + 1}) for k in range(9, 1000, 10)]
    check = loss.counter_check(reports, stamps)
    assert check is not None and check.lost == 0 and check.published == 790
    lost = stamps[:400] + stamps[401:]
    check = loss.counter_check(reports, lost)
    assert check is not None and check.lost == 1


@pytest.mark.graph
def test_recorder_loses_nothing_at_1khz_while_two_busy_loops_load_both_cores(tmp_path: Path) -> None:
    bag = tmp_path / "bag"
    summary = tmp_path / "summary.json"
    hogs: list[subprocess.Popen[bytes]] = []
    pub, pub_out = _start(  # the stream starts 1 s after the recorder matched, once the hogs run
        ["-m", "purpose_tools.demo_publisher", "--count", str(N_HOGGED), "--wait-subscriber", "--start-delay",
         "1.0"], HOG_DOMAIN, nice=HOG_NICE
    )
    rec = None
    try:
        pub_out.wait_for("ready", 30.0)
        rec, rec_out = _start([str(SCRIPTS / "record.py"), "--out", str(bag), "--summary-json", str(summary)],
                              HOG_DOMAIN)
        rec_out.wait_for("recording /joint_states", 30.0)
        hogs = [subprocess.Popen([*HOG_NICE, PY, "-c", "while True: pass"]) for _ in range(2)]
        line = pub_out.wait_for("published /joint_states", 30.0)
        assert line.split()[-1] == str(N_HOGGED)
        time.sleep(0.5)  # the last messages are in flight
        assert _stop(rec) == 0
        report = rec_out.rest()
    finally:
        for h in hogs:
            h.kill()
            h.wait()
        if rec is not None and rec.poll() is None:
            _stop(rec)
        assert _stop(pub) == 0
    counts = dict(re.findall(r"^\s+(/\S+)\s+\S+\s+(\d+)$", report, flags=re.M))
    assert int(counts["/joint_states"]) == N_HOGGED, report
    assert f"/joint_states: {N_HOGGED} stamps, step 1.000 ms: 0 gaps, 0 missing" in report
    s = json.loads(summary.read_text())
    assert s["lost"] == {} and s["counter_check"]["lost"] == 0 and s["counter_check"]["published"] > 3000
    effort, stamps = _joint_states(bag)
    np.testing.assert_array_equal(effort, np.arange(N_HOGGED, dtype=float))
    assert np.all(np.diff(stamps) == 1_000_000)
    cpu = re.search(r"^cpu: .*$", report, flags=re.M)
    print(cpu[0] if cpu else report)  # the recorder's CPU (pytest -s shows it)
