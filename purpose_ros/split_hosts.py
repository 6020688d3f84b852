"""Fast DDS profiles for the two-host deployment: workstation (planner) and real-time computer.

The paper's deployment splits a workstation, which plans, from the real-time computer, which
runs the tracker and the SEA driver. ``scripts/run_stack.py --split-hosts`` emulates it with two
network namespaces joined by a veth pair (``purpose_tools/netns.py``); this module writes and checks
the DDS profile of each host and builds each process's environment, as
:mod:`purpose_ros.localhost` does for the single-host (loopback-only) default.

Per host the profile has:

- one UDPv4 transport whitelisted to that host's veth address only (no 127.0.0.1: a
  participant announces every whitelisted address, and a 127.0.0.1 locator of the other host
  would be tried on this host's own loopback, where another process may own the same port);
  processes of the same host reach each other on that address, which stays local even while
  the link is down;
- on the real-time host also shared memory (driver and tracker, 1 kHz); the workstation has
  none, so nothing can ever pass between the hosts except over the veth;
- discovery by unicast only: ``metatrafficUnicastLocatorList`` on the host's address, an
  ``initialPeersList`` with both hosts' addresses, no multicast locator lists (Fast DDS then
  creates no multicast socket), the builtin transports off, the 250 ms announcement period of
  the loopback profile.

Fast DDS fails open (a missing or malformed file only logs ``XMLPARSER Error`` and falls back to
multicast on every interface), so :func:`check_profile` runs before anything starts, and
``ROS_AUTOMATIC_DISCOVERY_RANGE=SYSTEM_DEFAULT`` keeps rmw on the XML transports.
"""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

from purpose_ros import localhost

# Test addresses that exist only on the veth pair inside the two namespaces (a /30: two hosts).
PREFIX_LEN = 30
ANNOUNCEMENT_PERIOD_NS = 250_000_000
MAX_INITIAL_PEERS_RANGE = 32  # participants per host reachable through an initial peer


@dataclass(frozen=True)
class Host:
    """One emulated host: its label, network namespace, veth end and address."""

    label: str
    netns: str
    veth: str
    address: str
    shm: bool  # shared memory between the processes of this host

    @property
    def profile_name(self) -> str:
        return f"purpose_{self.label}.xml"


WORKSTATION = Host("ws", "purpose_ws", "veth-ws", "10.213.7.1", shm=False)
REALTIME = Host("rt", "purpose_rt", "veth-rt", "10.213.7.2", shm=True)
HOSTS: dict[str, Host] = {h.label: h for h in (WORKSTATION, REALTIME)}
ALLOWED_ADDRESSES = frozenset({"127.0.0.1", *(h.address for h in HOSTS.values())})

PROFILE_DIR_ENV = "PURPOSE_SPLIT_HOSTS_PROFILES"  # folder of the written profiles (set for children)
HOST_ENV = "PURPOSE_SPLIT_HOST"  # label of the host a process runs on


class SplitHostsProfileError(RuntimeError):
    """A split-hosts DDS profile is missing, does not parse, or would let traffic out."""


def _locator(address: str) -> str:
    return f"<locator><udpv4><address>{address}</address></udpv4></locator>"


def profile_xml(host: Host) -> str:
    """The Fast DDS 2.14 XML profile of ``host`` (default participant profile)."""
    udp = f"udp_{host.label}"
    descriptors = [
        f"<transport_descriptor><transport_id>{udp}</transport_id><type>UDPv4</type>\n"
        f"      <interfaceWhiteList><address>{host.address}</address></interfaceWhiteList>\n"
        f"      <maxInitialPeersRange>{MAX_INITIAL_PEERS_RANGE}</maxInitialPeersRange></transport_descriptor>"
    ]
    transports = [udp]
    if host.shm:
        descriptors.append("<transport_descriptor><transport_id>shm</transport_id><type>SHM</type>"
                           "</transport_descriptor>")
        transports.insert(0, "shm")
    peers = "".join(_locator(h.address) for h in HOSTS.values())
    return (
        '<?xml version="1.0" encoding="UTF-8" ?>\n'
        f"<!-- Fast DDS profile of the emulated host {host.label!r} (netns {host.netns}): UDP on "
        f"{host.address} only{', shared memory' if host.shm else ''}, unicast discovery with initial "
        "peers, no multicast. Written by purpose_ros.split_hosts; see docs/graph.md, Two hosts. -->\n"
        '<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles"><profiles>\n'
        "  <transport_descriptors>\n    " + "\n    ".join(descriptors) + "\n  </transport_descriptors>\n"
        f'  <participant profile_name="split_host_{host.label}" is_default_profile="true"><rtps>\n'
        "    <useBuiltinTransports>false</useBuiltinTransports>\n"
        "    <userTransports>" + "".join(f"<transport_id>{t}</transport_id>" for t in transports)
        + "</userTransports>\n"
        "    <builtin>\n"
        "      <discovery_config><leaseAnnouncement><sec>0</sec>"
        f"<nanosec>{ANNOUNCEMENT_PERIOD_NS}</nanosec></leaseAnnouncement></discovery_config>\n"
        f"      <metatrafficUnicastLocatorList>{_locator(host.address)}</metatrafficUnicastLocatorList>\n"
        f"      <initialPeersList>{peers}</initialPeersList>\n"
        "    </builtin>\n"
        "  </rtps></participant>\n"
        "</profiles></dds>\n"
    )


def write_profiles(folder: Path) -> dict[str, Path]:
    """Write every host's profile into ``folder``; label -> path (each checked)."""
    folder.mkdir(parents=True, exist_ok=True)
    out = {}
    for label, host in HOSTS.items():
        path = folder / host.profile_name
        path.write_text(profile_xml(host))
        check_profile(path, host)
        out[label] = path
    return out


def check_profile(path: Path, host: Host) -> None:
    """Raise :class:`SplitHostsProfileError` unless ``path`` parses and keeps ``host`` on its veth.

    Checked: the file exists and parses; builtin transports off; every UDP whitelist names only
    the host's own address; the metatraffic unicast locator is that address; no multicast locator
    list; initial peers only the two hosts' addresses (nothing else is ever addressed).
    """
    root = localhost.parse_profile(path, SplitHostsProfileError, "split-hosts DDS profile")

    def texts(tag: str, under: ET.Element = root) -> list[str]:
        return [(el.text or "").strip() for el in under.iter() if el.tag.rsplit("}", 1)[-1] == tag]

    def elements(tag: str) -> list[ET.Element]:
        return [el for el in root.iter() if el.tag.rsplit("}", 1)[-1] == tag]

    if texts("useBuiltinTransports") != ["false"]:
        raise SplitHostsProfileError(f"DDS profile {path} must disable the builtin transports")
    whitelisted = [a for wl in elements("interfaceWhiteList") for a in texts("address", wl)]
    if not whitelisted or set(whitelisted) != {host.address}:
        raise SplitHostsProfileError(
            f"DDS profile {path} must whitelist only {host.address} for UDP, has {whitelisted}")
    meta = [a for el in elements("metatrafficUnicastLocatorList") for a in texts("address", el)]
    if meta != [host.address]:
        raise SplitHostsProfileError(f"DDS profile {path}: metatraffic unicast must be {host.address}, has {meta}")
    multicast = elements("metatrafficMulticastLocatorList") + elements("defaultMulticastLocatorList")
    if multicast:
        raise SplitHostsProfileError(f"DDS profile {path} must not configure multicast")
    peers = [a for el in elements("initialPeersList") for a in texts("address", el)]
    expected = {h.address for h in HOSTS.values()}
    if set(peers) != expected:
        raise SplitHostsProfileError(f"DDS profile {path}: initial peers must be {sorted(expected)}, have {peers}")
    every = set(texts("address"))
    if not every <= ALLOWED_ADDRESSES:
        raise SplitHostsProfileError(f"DDS profile {path} names addresses outside the two hosts: "
                                     f"{sorted(every - ALLOWED_ADDRESSES)}")


def host_env(label: str, domain_id: int, profile_dir: Path, base: dict[str, str] | None = None) -> dict[str, str]:
    """A copy of ``base`` (default: this process's environment) for a process on host ``label``.

    Raises:
        KeyError: unknown host label.
        SplitHostsProfileError: that host's profile is missing or not confining.
    """
    host = HOSTS[label]
    path = (profile_dir / host.profile_name).resolve()
    check_profile(path, host)
    env = dict(os.environ if base is None else base)
    env.pop("ROS_LOCALHOST_ONLY", None)  # deprecated; would override the range
    env.update({
        "ROS_DOMAIN_ID": str(domain_id),
        "ROS_AUTOMATIC_DISCOVERY_RANGE": "SYSTEM_DEFAULT",  # rmw keeps the XML transports
        "FASTRTPS_DEFAULT_PROFILES_FILE": str(path),
        "RMW_IMPLEMENTATION": "rmw_fastrtps_cpp",
        PROFILE_DIR_ENV: str(profile_dir.resolve()),
        HOST_ENV: label,
    })
    return env


def configure(label: str, domain_id: int, profile_dir: Path) -> dict[str, str]:
    """Set host ``label``'s variables in this process (call before importing rclpy)."""
    env = host_env(label, domain_id, profile_dir)
    os.environ.pop("ROS_LOCALHOST_ONLY", None)
    os.environ.update(env)
    return env


def allowed_bind_addresses(label: str) -> frozenset[str]:
    """Addresses a UDP socket of a process on host ``label`` may be bound to."""
    return frozenset({"127.0.0.1", HOSTS[label].address})


def _use_in_localhost(label: str, profile_dir: Path) -> None:
    """Make :mod:`purpose_ros.localhost` hand out host ``label``'s variables in this process.

    Every node calls ``localhost.configure()`` before importing rclpy, which would point Fast DDS
    back at the loopback profile; its ``configure`` and ``child_env`` both take their variables
    from ``loopback_env``, so replacing that one function moves the whole process to this host.
    """
    from purpose_ros import localhost

    def split_env(domain_id: int | None = None) -> dict[str, str]:
        if domain_id is None:
            domain_id = int(os.environ.get("ROS_DOMAIN_ID", localhost.DEFAULT_DOMAIN_ID))
        env = host_env(label, domain_id, profile_dir, base={})
        return env

    localhost.loopback_env = split_env  # type: ignore[assignment]


def main(argv: list[str]) -> None:
    """``python -m purpose_ros.split_hosts (-m MODULE | SCRIPT) [ARGS...]``: run a module or script
    as ``__main__`` on the host named by ``PURPOSE_SPLIT_HOST`` (profiles in
    ``PURPOSE_SPLIT_HOSTS_PROFILES``), with that host's DDS profile checked and set first."""
    import runpy
    import sys

    label = os.environ.get(HOST_ENV)
    folder = os.environ.get(PROFILE_DIR_ENV)
    if label not in HOSTS or not folder or not argv or (argv[0] == "-m" and len(argv) < 2):
        sys.exit(f"usage: {HOST_ENV}=ws|rt {PROFILE_DIR_ENV}=DIR python -m purpose_ros.split_hosts "
                 "(-m MODULE | SCRIPT) [ARGS...]")
    domain_id = int(os.environ.get("ROS_DOMAIN_ID", "42"))
    try:
        configure(label, domain_id, Path(folder))
    except SplitHostsProfileError as exc:
        sys.exit(f"error: {exc}")
    _use_in_localhost(label, Path(folder))
    if argv[0] == "-m":
        sys.argv = [argv[1], *argv[2:]]
        runpy.run_module(argv[1], run_name="__main__", alter_sys=True)
    else:
        script = Path(argv[0]).resolve()
        sys.argv = [str(script), *argv[1:]]
        sys.path[0] = str(script.parent)
        runpy.run_path(str(script), run_name="__main__")


if __name__ == "__main__":
    import sys as _sys

    main(_sys.argv[1:])
