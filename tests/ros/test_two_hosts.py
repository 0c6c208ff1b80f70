"""The README's two-machine recipe, on two hosts made of two network namespaces joined by a veth pair.

Host A and host B are network namespaces with nothing but their loopback and one end each of a
veth pair (addresses of the test's choosing, on that link only). The README's Networking block
runs as written: its "machine A" lines in A (the plant), its "machine B" lines in B (the
recorder, then the ILC), each with ``ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET`` and its domain, which
the lines set themselves, so SUBNET exists inside the two namespaces only (every other process of
the test run keeps LOCALHOST). The two namespaces share this machine's ``/dev/shm``, which two
machines do not, so Fast DDS's shared-memory transport is turned off there
(``FASTDDS_BUILTIN_TRANSPORTS=UDPv4``) and the traffic must cross the link.

Checked: the loop learns as on one host (the same error sequence, to the last bit, as an
in-process run of the same pair); the link carried it (the veth ends' byte counters); and none of
it left through the machine's own interfaces: a packet capture on every interface of the outer
namespace (checked first to see a test packet of that domain) sees no RTPS packet of the domain,
and the transmit counters of every outer interface are read before and after and reported.
Skipped, saying why, where namespaces cannot be made (not root, no ``ip``, no permission).
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import socket
import struct
import subprocess
import threading
import time
from pathlib import Path

import pytest

from ilc_qp_ros.report import read_bag

import ros_helpers
from harness import file_values, learned_alone
from readme import make_workspace, readme_hosts

REPO = ros_helpers.REPO
LEARNED = "learning stopped: trial limit reached (15 trials)"
LINK = ("10.231.7.1/24", "10.231.7.2/24")


def _ip(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)


def _tx_counters() -> dict[str, tuple[int, int]]:
    """(packets, bytes) transmitted, per interface of this (the outer) namespace."""
    out = {}
    for dev in sorted(os.listdir("/sys/class/net")):
        stats = Path("/sys/class/net") / dev / "statistics"
        out[dev] = (int((stats / "tx_packets").read_text()), int((stats / "tx_bytes").read_text()))
    return out


class Capture:
    """Outgoing IPv4 UDP packets with an RTPS payload to the ports of one DDS domain, on every interface."""

    def __init__(self, domain: int) -> None:
        # the domain's ports: PB + DG * domain + (0..249) with PB 7400, DG 250 (the RTPS port mapping)
        self.lo, self.hi = 7400 + 250 * domain, 7400 + 250 * domain + 249
        self.sock = socket.socket(socket.AF_PACKET, socket.SOCK_RAW, socket.ntohs(0x0003))
        self.sock.settimeout(0.2)
        self.hits: dict[str, int] = {}
        self.seen = 0
        self._stop = False
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self._stop:
            try:
                data, addr = self.sock.recvfrom(65535)
            except socket.timeout:
                continue
            except OSError:
                return
            ifname, proto, pkttype, hatype = addr[:4]
            if pkttype != socket.PACKET_OUTGOING:
                continue
            self.seen += 1
            off = 14  # ARPHRD_ETHER (1) and ARPHRD_LOOPBACK (772) frames start with a 14-byte header
            if hatype not in (1, 772) or proto != 0x0800 or len(data) < off + 28:
                continue
            ihl = (data[off] & 0x0F) * 4
            if data[off + 9] != 17:  # UDP
                continue
            dport = struct.unpack("!H", data[off + ihl + 2: off + ihl + 4])[0]
            payload = data[off + ihl + 8: off + ihl + 12]
            if self.lo <= dport <= self.hi and payload == b"RTPS":
                self.hits[ifname] = self.hits.get(ifname, 0) + 1

    def stop(self) -> None:
        self._stop = True
        self.thread.join(timeout=2.0)
        self.sock.close()


def _reasons_to_skip() -> str:
    if os.geteuid() != 0:
        return "network namespaces need root (this test run is not root)"
    if shutil.which("ip") is None:
        return "no `ip` command (iproute2) on this machine; .ci/run installs it where apt-get can"
    probe = f"ilc_probe_{os.getpid()}"
    made = _ip("netns", "add", probe)
    if made.returncode != 0:
        return f"cannot make a network namespace here: {made.stderr.strip()}"
    _ip("netns", "del", probe)
    return ""


@pytest.fixture
def two_hosts():
    why = _reasons_to_skip()
    if why:
        pytest.skip(why)
    a, b = f"ilc_a_{os.getpid()}", f"ilc_b_{os.getpid()}"
    va, vb = f"ilcva{os.getpid() % 10000}", f"ilcvb{os.getpid() % 10000}"
    try:
        for cmd in (("netns", "add", a), ("netns", "add", b),
                    ("link", "add", va, "netns", a, "type", "veth", "peer", "name", vb, "netns", b),
                    ("-n", a, "addr", "add", LINK[0], "dev", va), ("-n", b, "addr", "add", LINK[1], "dev", vb),
                    ("-n", a, "link", "set", "lo", "up"), ("-n", b, "link", "set", "lo", "up"),
                    ("-n", a, "link", "set", va, "up"), ("-n", b, "link", "set", vb, "up"),
                    ("-n", a, "route", "add", "224.0.0.0/4", "dev", va),
                    ("-n", b, "route", "add", "224.0.0.0/4", "dev", vb)):
            res = _ip(*cmd)
            assert res.returncode == 0, f"ip {' '.join(cmd)}: {res.stderr}"
        yield {"A": a, "B": b}, {"A": va, "B": vb}
    finally:
        _ip("netns", "del", a)
        _ip("netns", "del", b)


def _veth_bytes(ns: str, dev: str) -> tuple[int, int]:
    out = subprocess.run(["ip", "netns", "exec", ns, "cat", f"/sys/class/net/{dev}/statistics/tx_bytes",
                          f"/sys/class/net/{dev}/statistics/rx_bytes"], capture_output=True, text=True, check=True)
    tx, rx = out.stdout.split()
    return int(tx), int(rx)


def _one_host_run() -> list[float]:
    """The same plant and ILC, in-process on one host: the error sequence to compare with."""
    return learned_alone(file_values(REPO / "ilc_qp_ros/config/feasible.yaml"),
                         file_values(REPO / "sim_plant/config/default.yaml"),
                         lambda ilc: bool(ilc.supervisor.stopped), "one-host run")


def test_the_two_machine_recipe_learns_across_two_hosts_and_nothing_leaves_them(two_hosts, tmp_path):
    hosts, veth = two_hosts
    lines = readme_hosts()
    assert set(lines) == {"A", "B"} and len(lines["A"]) == 1 and len(lines["B"]) == 2, lines
    domain = int(re.search(r"ROS_DOMAIN_ID=(\d+)", lines["A"][0]).group(1))
    assert all("ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET" in x and f"ROS_DOMAIN_ID={domain}" in x
               for x in lines["A"] + lines["B"])
    alone = _one_host_run()

    ws, env = make_workspace(tmp_path, FASTDDS_BUILTIN_TRANSPORTS="UDPv4")
    assert env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"  # SUBNET only where the README's lines set it

    capture = Capture(domain)
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # the capture must see such a packet
    probe.sendto(b"RTPS" + bytes(16), ("127.0.0.1", capture.lo))
    probe.close()
    assert ros_helpers.wait_for(lambda: capture.hits.get("lo", 0) >= 1, 5.0), "the capture sees nothing"
    capture.hits.clear()
    before = _tx_counters()
    veth_before = {h: _veth_bytes(hosts[h], veth[h]) for h in "AB"}

    procs: list[tuple[str, subprocess.Popen, Path]] = []

    def start(host: str, line: str) -> None:
        log = tmp_path / f"{host}{len(procs)}.log"
        with open(log, "wb") as out:
            procs.append((line, subprocess.Popen(["ip", "netns", "exec", hosts[host], "bash", "-c", line], cwd=ws,
                                                 env=env, stdout=out, stderr=subprocess.STDOUT,
                                                 start_new_session=True), log))

    try:
        start("A", lines["A"][0])
        start("B", lines["B"][0])  # the recorder first
        assert ros_helpers.wait_for(lambda: "recording" in procs[1][2].read_text(), 30.0), procs[1][2].read_text()
        time.sleep(2.0)
        start("B", lines["B"][1])
        ilc_log = procs[2][2]
        ok = ros_helpers.wait_for(lambda: LEARNED in ilc_log.read_text() or any(p.poll() is not None
                                                                               for _, p, _ in procs), 120.0)
        assert ok and LEARNED in ilc_log.read_text(), "\n".join(f"--- {x}\n{log.read_text()[-1500:]}"
                                                                for x, _, log in procs)
        time.sleep(0.5)
        for line, proc, log in reversed(procs):
            assert ros_helpers.stop_process(proc, signal.SIGINT, timeout_s=20.0) == 0, (line, log.read_text()[-2000:])
    finally:
        for _, proc, _ in procs:
            ros_helpers.stop_process(proc, signal.SIGKILL)
        capture.stop()
    after = _tx_counters()
    veth_after = {h: _veth_bytes(hosts[h], veth[h]) for h in "AB"}

    out = re.search(r"--output (\S+)", lines["B"][0]).group(1)
    contents = read_bag(ws / out)
    across = [t.diagnostics.rms_error for t in contents.trials]
    sent = {h: veth_after[h][0] - veth_before[h][0] for h in "AB"}
    outer = {dev: (after[dev][0] - before[dev][0], after[dev][1] - before[dev][1]) for dev in after if dev in before}
    print(f"\nacross two hosts: {['%.4g' % e for e in across]}\nveth bytes sent: A {sent['A']}, B {sent['B']}; "
          f"outer interfaces (packets, bytes) sent meanwhile, all traffic of the machine: {outer}; "
          f"RTPS packets of domain {domain} captured leaving them: {capture.hits or 0} "
          f"(of {capture.seen} outgoing packets seen)")
    assert across == alone  # learns as on one host, to the last bit
    assert len(contents.trials) == 15 and contents.message_counts["/joint_states"] == 15 * 101
    # the loop crossed the link: 15 records of 3 x 101 x 8 bytes and more from A, 15 references from B
    assert sent["A"] > 15 * 5 * 101 * 8 and sent["B"] > 15 * 100 * 8, sent
    assert not capture.hits, f"SUBNET traffic of domain {domain} left the namespaces: {capture.hits}"
    assert set(after) == set(before)  # no interface came or went in the outer namespace
