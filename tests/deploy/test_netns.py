"""Emulated hosts (deploy/runtime/netns.py): TCP over the bridge, partitions, kills and cleanup.

Everything runs as root inside namespaces these tests create on 10.213.0.0/24; no test sends a
packet from the root namespace. Each test checks that the namespaces and `vpm` links it found are
exactly those left when it ends, and every network is stopped by a finalizer even on failure.
"""

from __future__ import annotations

import os
import select
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from pyroute2 import IPRoute, NetNS, netns

from deploy.runtime.netns import (
    EmulatedNetwork,
    NetnsError,
    check_support,
    cleanup_leftovers,
    dump_links,
    leftovers,
    live_tags,
    ns_name,
    tag_of,
)

REPO = Path(__file__).resolve().parents[2]
PORT = 5000  # inside the namespaces: nothing else listens there


def _support_problem() -> str | None:
    if not sys.platform.startswith("linux"):
        return "network namespaces are Linux only"
    try:
        check_support()
    except NetnsError as exc:
        return str(exc)
    return None


_PROBLEM = _support_problem()
pytestmark = pytest.mark.skipif(_PROBLEM is not None, reason=f"cannot emulate hosts: {_PROBLEM}")

SERVER = """
import socket, sys
s = socket.socket()
s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
s.bind((sys.argv[1], int(sys.argv[2])))
s.listen()
print("listening", flush=True)
while True:
    c, _ = s.accept()
    with c:
        n = 0
        while chunk := c.recv(65536):  # until the client shuts its side
            n += len(chunk)
        c.sendall(str(n).encode())
"""

CLIENT = """
import socket, sys, time
addr, port, size, tries = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
for _ in range(tries):
    try:
        with socket.create_connection((addr, port), timeout=1.0) as c:
            c.sendall(b"x" * size)
            c.shutdown(socket.SHUT_WR)
            print(c.recv(64).decode(), flush=True)
            sys.exit(0)
    except OSError as exc:
        err = exc
        time.sleep(0.2)
print("failed", type(err).__name__, flush=True)
sys.exit(1)
"""


# ---- fixtures -----------------------------------------------------------------------------------


def _snapshot() -> set[str]:
    links = {link.get_attr("IFLA_IFNAME") for link in dump_links()}
    return set(netns.listnetns()) | {n for n in links if n.startswith("vpm")}


def _live_elsewhere() -> set[str]:
    return {tag for tag, pid in live_tags().items() if pid != os.getpid()}


@pytest.fixture(autouse=True)
def _leaves_no_trace() -> Iterator[None]:
    before = _snapshot()
    # Left out of the comparison: other sessions' live networks, which come and go on their own,
    # and what killed runs had left before this test (cleanup_leftovers() here may remove it).
    # Computed after the listing, so a network in it has its owner marked by then.
    others = _live_elsewhere() | {tag_of(n) for n in leftovers()}
    yield
    after = _snapshot()
    others |= _live_elsewhere()
    assert {n for n in after if tag_of(n) not in others} == {
        n for n in before if tag_of(n) not in others
    }


@pytest.fixture
def make_net() -> Iterator[Callable[[int], EmulatedNetwork]]:
    made: list[EmulatedNetwork] = []

    def make(n_hosts: int = 2) -> EmulatedNetwork:
        net = EmulatedNetwork(n_hosts)
        made.append(net)
        return net.start()

    yield make
    for net in made:
        net.stop()


def _names_of(tag: str) -> list[str]:
    links = [link.get_attr("IFLA_IFNAME") for link in dump_links()]
    return [n for n in [*netns.listnetns(), *links] if tag_of(n) == tag]


def _read_line(proc: subprocess.Popen, timeout: float) -> str:
    ready, _, _ = select.select([proc.stdout], [], [], timeout)
    assert ready, f"no output from pid {proc.pid} in {timeout} s"
    return proc.stdout.readline().strip()


def _serve(net: EmulatedNetwork, host: str) -> subprocess.Popen:
    proc = net.popen(
        host,
        [sys.executable, "-c", SERVER, net.host(host).address, str(PORT)],
        stdout=subprocess.PIPE,
        text=True,
    )
    assert _read_line(proc, 10.0) == "listening"
    return proc


def _connect(net: EmulatedNetwork, host: str, to: str, size: int, tries: int) -> tuple[int, str]:
    proc = net.popen(
        host,
        [sys.executable, "-c", CLIENT, net.host(to).address, str(PORT), str(size), str(tries)],
        stdout=subprocess.PIPE,
        text=True,
    )
    out, _ = proc.communicate(timeout=5.0 + 1.5 * tries)
    return proc.returncode, out.strip()


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


# ---- tests --------------------------------------------------------------------------------------


@pytest.mark.timeout(30)
def test_tcp_between_two_hosts_and_counters(make_net):
    net = make_net(2)
    h0, h1 = net.host("h0"), net.host("h1")
    assert (h0.address, h1.address) == ("10.213.0.1", "10.213.0.2")
    assert h0.netns == f"vpm-{net.tag}-h0" and h0.ifname == "eth0"
    assert all(len(h.peer) <= 15 and h.peer.startswith("vpm") for h in net.hosts)
    sent0, recv0 = net.counters("h0")
    sent1, recv1 = net.counters("h1")
    _serve(net, "h0")
    assert _connect(net, "h1", "h0", size=200_000, tries=5) == (0, "200000")
    s0, r0 = net.counters("h0")
    s1, r1 = net.counters("h1")
    assert s1 - sent1 >= 200_000 and r0 - recv0 >= 200_000  # the payload, h1 -> h0
    assert s0 > sent0 and r1 > recv1  # acks and the reply, h0 -> h1
    n = 500
    t = time.perf_counter()
    for _ in range(n):
        net.counters("h0")
    assert (time.perf_counter() - t) / n < 1e-3


@pytest.mark.timeout(30)
def test_network_reaches_nothing_else(make_net):
    net = make_net(2)
    with IPRoute() as ipr:
        br = ipr.link_lookup(ifname=net.bridge)[0]
        assert ipr.get_addr(index=br) == ()
        ports = {
            link.get_attr("IFLA_IFNAME")
            for link in dump_links()
            if link.get_attr("IFLA_MASTER") == br
        }
        assert ports == {h.peer for h in net.hosts}
        # `route get` only looks the route up; nothing is sent.
        assert all(r.get_attr("RTA_OIF") != br for r in ipr.route("get", dst="10.213.0.1"))
        assert not [r for r in ipr.route("dump", table=254) if r.get_attr("RTA_OIF") == br]
    for h in net.hosts:
        with NetNS(h.netns, flags=0) as ns:
            routes = {(r.get_attr("RTA_DST"), r["dst_len"]) for r in ns.route("dump", table=254)}
            assert routes == {("10.213.0.0", 24), ("224.0.0.0", 4)}  # no default route
            names = {link.get_attr("IFLA_IFNAME") for link in ns.get_links()}
            assert names == {"lo", "eth0"}


@pytest.mark.timeout(30)
def test_set_link_partitions_and_heals(make_net):
    net = make_net(2)
    _serve(net, "h0")
    assert _connect(net, "h1", "h0", size=10, tries=5) == (0, "10")
    net.set_link("h1", up=False)
    code, out = _connect(net, "h1", "h0", size=10, tries=1)
    assert code == 1 and out.startswith("failed"), out
    net.set_link("h1", up=True)
    assert _connect(net, "h1", "h0", size=10, tries=15) == (0, "10")


@pytest.mark.timeout(30)
def test_kill_host_kills_everything_in_it_and_nothing_else(make_net):
    net = make_net(2)
    a = net.popen("h0", ["sleep", "60"])
    b = net.popen("h0", ["sleep", "60"])
    # Started by hand with preexec(), and with a grandchild that no Popen object knows of.
    c = subprocess.Popen(
        ["sh", "-c", "sleep 60 & wait"], preexec_fn=net.preexec("h0"), start_new_session=True
    )
    other = net.popen("h1", ["sleep", "60"])
    deadline = time.monotonic() + 10
    while len(net.pids("h0")) < 4 and time.monotonic() < deadline:
        time.sleep(0.02)
    assert {a.pid, b.pid, c.pid} <= set(net.pids("h0")) and len(net.pids("h0")) == 4
    assert net.pids("h1") == [other.pid]
    assert net.kill_host("h0") == 4
    assert net.pids("h0") == []
    assert [p.wait(timeout=5) for p in (a, b, c)] == [-signal.SIGKILL] * 3
    assert other.poll() is None and net.pids("h1") == [other.pid]
    assert net.kill_host("h0") == 0


@pytest.mark.timeout(30)
def test_stop_is_idempotent_and_removes_everything_after_a_kill():
    net = EmulatedNetwork(2)
    net.stop()  # never started: nothing to do, nothing raised
    try:
        net.start()
        sleeper = net.popen("h1", ["sleep", "60"])
        assert len(_names_of(net.tag)) == 5  # two namespaces, two veth ends, the bridge
        net.kill_host("h0")
    finally:
        net.stop()
    net.stop()
    assert _names_of(net.tag) == []
    assert sleeper.wait(timeout=5) == -signal.SIGKILL
    assert [n for n in leftovers() if tag_of(n) == net.tag] == []


@pytest.mark.timeout(30)
def test_with_block_that_raises_still_cleans_up():
    with pytest.raises(RuntimeError, match="boom"), EmulatedNetwork(3) as net:
        sleeper = net.popen("h2", ["sleep", "60"])
        raise RuntimeError("boom")
    assert _names_of(net.tag) == []
    assert sleeper.wait(timeout=5) == -signal.SIGKILL
    assert [n for n in leftovers() if tag_of(n) == net.tag] == []


@pytest.fixture
def killed_emulator() -> Iterator[tuple[str, int]]:
    """A child process that builds a network, starts a sleeper in it, and is SIGKILLed."""
    tag = "dead" + os.urandom(1).hex()
    script = (
        "import sys, time\n"
        "from deploy.runtime.netns import EmulatedNetwork\n"
        f"net = EmulatedNetwork(2, tag={tag!r}).start()\n"
        "print(net.popen('h0', ['sleep', '60']).pid, flush=True)\n"
        "time.sleep(60)\n"
    )
    child = subprocess.Popen(
        [sys.executable, "-c", script], cwd=REPO, stdout=subprocess.PIPE, text=True
    )
    try:
        sleeper = int(_read_line(child, 15.0))
        child.kill()
        child.wait(timeout=5)
        yield tag, sleeper
    finally:
        child.kill()
        child.wait(timeout=5)
        cleanup_leftovers()  # the child's owner is dead now, so all of it counts as leftovers


@pytest.mark.timeout(30)
def test_cleanup_leftovers_after_a_killed_run(make_net, killed_emulator):
    tag, sleeper = killed_emulator
    live = make_net(1)
    by_hand = ns_name("feed01", 0)  # as a run killed between two namespaces would leave it
    netns.create(by_hand)
    try:
        found = leftovers()
        dead = {f"vpm-{tag}-h0", f"vpm-{tag}-h1", f"vpm{tag}-h0", f"vpm{tag}-h1", f"vpm{tag}-br"}
        assert dead | {by_hand} <= set(found)
        assert not [n for n in found if tag_of(n) == live.tag]  # its owner (we) still runs
        assert _alive(sleeper)
        removed = cleanup_leftovers()
        assert dead | {by_hand} <= set(removed)
        assert _names_of(tag) == [] and by_hand not in netns.listnetns()
        assert leftovers() == []
        assert not _alive(sleeper)
        assert len(_names_of(live.tag)) == 3 and live.pids("h0") == []
    finally:
        if by_hand in netns.listnetns():
            netns.remove(by_hand)


INTERRUPTIBLE = """
import signal
from deploy.runtime.netns import EmulatedNetwork

def interrupt(signum, frame):
    raise KeyboardInterrupt

signal.signal(signal.SIGTERM, interrupt)  # as `vpm emulate` has it
for i in range(3):
    with EmulatedNetwork(3) as net:
        print("up", net.tag, flush=True)
"""


@pytest.mark.timeout(60)
def test_start_survives_a_python_sigterm_handler():
    # pyroute2 SIGTERMs the children it forks; with this handler inherited, such a child used to
    # unwind the parent's stack and leave the parent waiting on netlink forever.
    child = subprocess.Popen(
        [sys.executable, "-c", INTERRUPTIBLE],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        out, err = child.communicate(timeout=30)
    finally:
        if child.poll() is None:
            child.kill()
            child.communicate()
            cleanup_leftovers()  # its owner is dead now
    assert child.returncode == 0, err
    assert [line.split()[0] for line in out.splitlines()] == ["up"] * 3
    assert "KeyboardInterrupt" not in err
