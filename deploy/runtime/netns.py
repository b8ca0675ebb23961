"""Emulated hosts: one Linux network namespace per host, all on one private bridge, via pyroute2.

`EmulatedNetwork(n)` builds namespaces `vpm-<tag>-h0`, `vpm-<tag>-h1`, ..., each with `lo` up and
one end of a veth pair (`eth0`, address `<subnet_prefix>.<i+1>/24`); the other end (`vpm<tag>-h<i>`)
stays in the root namespace as a port of the bridge `vpm<tag>-br`. The bridge has no address and no
other port, and the namespaces have no default route, so the hosts reach each other and nothing
else, and the root namespace gets no route into the subnet. The object owns what it created:
`stop()` (also run by the context manager, and by `start()` when it fails half-way) SIGKILLs every
process still inside the namespaces and removes veths, namespaces and bridge, and is idempotent.
The bridge carries its creator's pid and start time in its alias, so `leftovers()` and
`cleanup_leftovers()` (Mininet's `mn -c`) find and remove what a killed run left behind, while a
network whose creator still runs, in this process or another, is left alone.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import errno
import functools
import ipaddress
import os
import re
import secrets
import signal
import subprocess
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from types import TracebackType
from typing import Any

from pyroute2 import IPRoute, NetNS, netns
from pyroute2.netlink.exceptions import NetlinkDumpInterrupted, NetlinkError

PREFIX = "vpm"
NETNS_DIR = "/run/netns"  # where `ip netns` and pyroute2 bind-mount named namespaces
HOST_IFNAME = "eth0"
KILL_WAIT_S = 5.0  # how long kill_host() waits for SIGKILLed processes to be gone
MAX_TAG_LEN = 7  # "vpm" + tag + "-h253" must fit Linux's 15-character interface names
MAX_HOSTS = 254  # .1 ... .254 of one /24

_CLONE_NEWNET = 0x40000000
# Names this module makes, and nothing else: cleanup must never touch a stranger's namespace.
_TAG = rf"[0-9a-z]{{1,{MAX_TAG_LEN}}}"
_NS_RE = re.compile(rf"^{PREFIX}-(?P<tag>{_TAG})-h\d{{1,3}}$")
_LINK_RE = re.compile(rf"^{PREFIX}(?P<tag>{_TAG})-(?P<what>br|h\d{{1,3}})$")
_OWNER_RE = re.compile(rf"^{PREFIX} owner=(?P<pid>\d+):(?P<start>\d+)$")
# The byte counters should see the robots' traffic, not the kernel's IPv6 chatter (DAD, router
# solicitations, MLD reports). Root-side links get IPv6 switched off by sysctl; inside a namespace
# that sysctl is out of reach, so the host end gets no link-local address, which is as quiet.
_NO_IPV6_LL = {"attrs": [["AF_INET6", {"attrs": [["IFLA_INET6_ADDR_GEN_MODE", 1]]}]]}


class NetnsError(RuntimeError):
    """Emulation cannot work here; str() is one clear line."""


@dataclass(frozen=True)
class EmulatedHost:
    name: str  # "h0", "h1", ...
    netns: str  # namespace name, e.g. "vpm-<tag>-h0"
    address: str  # e.g. "10.213.0.1" (h0 = .1, h1 = .2, ...)
    ifname: str  # the interface inside the namespace, e.g. "eth0"
    peer: str  # the veth end in the root namespace, attached to the bridge


def ns_name(tag: str, index: int) -> str:
    return f"{PREFIX}-{tag}-h{index}"


def peer_name(tag: str, index: int) -> str:
    return f"{PREFIX}{tag}-h{index}"


def bridge_name(tag: str) -> str:
    return f"{PREFIX}{tag}-br"


def tag_of(name: str) -> str | None:
    """The tag in a namespace or link name this module makes; None for any other name."""
    m = _NS_RE.match(name) or _LINK_RE.match(name)
    return m["tag"] if m else None


def check_support() -> None:
    """Raise NetnsError (one clear line) if not root or namespaces/veth/bridge cannot be made.

    The second is found out by building and removing a throwaway one-host network.
    """
    if os.geteuid() != 0:
        raise NetnsError(
            "vpm emulate needs root (it creates network namespaces, veth pairs and a bridge); "
            "run it with sudo"
        )
    probe = EmulatedNetwork(1)
    try:
        probe.start()
    except Exception as exc:
        raise NetnsError(
            f"network namespaces/veth/bridge cannot be created here: {_one_line(exc)}"
        ) from exc
    finally:
        probe.stop()


class EmulatedNetwork:
    """`n_hosts` namespaces on one bridge; owns and removes everything it creates."""

    def __init__(
        self, n_hosts: int, tag: str | None = None, subnet_prefix: str = "10.213.0"
    ) -> None:
        if not 1 <= n_hosts <= MAX_HOSTS:
            raise ValueError(f"n_hosts must be in 1..{MAX_HOSTS}, not {n_hosts}")
        tag = secrets.token_hex(3) if tag is None else tag
        if not re.fullmatch(_TAG, tag):
            raise ValueError(f"tag must be 1-{MAX_TAG_LEN} characters of [0-9a-z], not {tag!r}")
        try:
            ipaddress.IPv4Network(f"{subnet_prefix}.0/24")
        except ValueError as exc:
            raise ValueError(f"subnet_prefix must be three octets, not {subnet_prefix!r}") from exc
        self.tag = tag
        self.subnet_prefix = subnet_prefix
        self.bridge = bridge_name(tag)
        self.hosts: list[EmulatedHost] = [
            EmulatedHost(
                name=f"h{i}",
                netns=ns_name(tag, i),
                address=f"{subnet_prefix}.{i + 1}",
                ifname=HOST_IFNAME,
                peer=peer_name(tag, i),
            )
            for i in range(n_hosts)
        ]
        self._by_name = {h.name: h for h in self.hosts}
        # What this object created, so stop() never removes a same-named thing it did not make.
        self._made_bridge = False
        self._made_ns: list[str] = []
        self._made_peers: list[str] = []
        self._children: list[subprocess.Popen] = []
        self._owner = os.getpid()
        self._sysfs: dict[str, tuple[str, str]] = {
            h.name: (
                f"/sys/class/net/{h.peer}/statistics/rx_bytes",
                f"/sys/class/net/{h.peer}/statistics/tx_bytes",
            )
            for h in self.hosts
        }

    def __repr__(self) -> str:
        return f"EmulatedNetwork({len(self.hosts)}, tag={self.tag!r})"

    def host(self, name: str) -> EmulatedHost:
        try:
            return self._by_name[name]
        except KeyError:
            raise KeyError(f"no host {name!r} in {self!r}") from None

    # ---- life cycle ---------------------------------------------------------------------

    def start(self) -> EmulatedNetwork:
        """Namespaces, lo up in each, veth pairs, bridge, addresses /24, all up."""
        if self._made_bridge:
            return self
        self._owner = os.getpid()
        try:
            with _signals_held(), IPRoute() as ipr:
                # Without snooping the bridge floods multicast (Zenoh scouting) like a hub and
                # sends no IGMP of its own.
                ipr.link("add", ifname=self.bridge, kind="bridge", br_mcast_snooping=0)
                # The bridge first and removed last: its alias names the owner, so a concurrent
                # cleanup_leftovers() sees a live network from the first namespace on.
                self._made_bridge = True
                br = _own_bridge(ipr, self.bridge)
                for h in self.hosts:
                    self._add_host(ipr, br, h)
                ipr.link("set", index=br, state="up")
        except BaseException as exc:  # KeyboardInterrupt too: nothing may be left half-built
            self.stop()
            if isinstance(exc, NetnsError) or not isinstance(exc, Exception):
                raise
            if isinstance(exc, NetlinkError) and exc.code == errno.EEXIST:
                raise NetnsError(
                    f"cannot build {self!r}: a link or namespace with tag {self.tag!r} exists "
                    "(another run, or leftovers: see cleanup_leftovers())"
                ) from exc
            raise NetnsError(f"cannot build {self!r}: {_one_line(exc)}") from exc
        return self

    def _add_host(self, ipr: IPRoute, br: int, h: EmulatedHost) -> None:
        if os.path.exists(os.path.join(NETNS_DIR, h.netns)):
            raise NetnsError(
                f"cannot build {self!r}: namespace {h.netns} exists "
                "(another run, or leftovers: see cleanup_leftovers())"
            )
        netns.create(h.netns, libc=_libc())
        self._made_ns.append(h.netns)
        # The inside end is created directly in the namespace: no rename, no name clash with
        # the root namespace's own eth0.
        ipr.link("add", ifname=h.peer, kind="veth", peer={"ifname": h.ifname, "net_ns_fd": h.netns})
        self._made_peers.append(h.peer)
        peer = ipr.link_lookup(ifname=h.peer)[0]
        _disable_ipv6(h.peer)
        ipr.link("set", index=peer, master=br, state="up")
        # flags=0: never create a namespace by accident.
        with NetNS(h.netns, flags=0, libc=_libc()) as ns:
            ns.link("set", index=ns.link_lookup(ifname="lo")[0], state="up")
            eth = ns.link_lookup(ifname=h.ifname)[0]
            ns.link("set", index=eth, IFLA_AF_SPEC=_NO_IPV6_LL)
            ns.addr("add", index=eth, address=h.address, prefixlen=24)
            ns.link("set", index=eth, state="up")
            # Multicast (Zenoh scouting) needs a route; this one only reaches the bridge.
            ns.route("add", dst="224.0.0.0/4", oif=eth, scope="link")

    def stop(self) -> None:
        """SIGKILL every process still inside, remove veths, namespaces and bridge; idempotent."""
        if os.getpid() != self._owner:
            return  # a forked copy of the owner: the network is not this process's to remove
        problems: list[str] = []
        for name in list(self._made_ns):
            try:
                _kill_in_netns(name, self._reap)
            except NetnsError as exc:
                problems.append(str(exc))  # remove the rest anyway; the namespace dies with them
        self._reap()
        with IPRoute() as ipr:
            # Deleting the root end of a veth deletes both ends, so the namespaces hold no links.
            for peer in list(self._made_peers):
                _del_link(ipr, peer, problems)
                self._made_peers.remove(peer)
            for name in list(self._made_ns):
                _remove_netns(name, problems)
                self._made_ns.remove(name)
            if self._made_bridge:
                _del_link(ipr, self.bridge, problems)
                self._made_bridge = False
        if problems:
            raise NetnsError(f"stopping {self!r}: " + "; ".join(problems))

    def __enter__(self) -> EmulatedNetwork:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()

    # ---- hosts --------------------------------------------------------------------------

    def set_link(self, host: str, up: bool) -> None:
        """Partition (up=False) or heal one host by taking the root end of its veth down or up.

        The host keeps its address and routes and sees only a lost carrier, as a robot out of
        radio range would: its packets vanish, its open TCP connections stall rather than reset.
        """
        h = self.host(host)
        with IPRoute() as ipr:
            ipr.link("set", index=_lookup(ipr, h.peer), state="up" if up else "down")

    def counters(self, host: str) -> tuple[int, int]:
        """(bytes_sent, bytes_received) of the host's interface.

        Read from sysfs for the root end of its veth, with rx/tx swapped (what the host sends the
        peer receives): two small file reads, no netlink socket and no namespace switch.
        """
        rx_path, tx_path = self._sysfs[self.host(host).name]
        try:
            with open(rx_path, "rb", buffering=0) as f:
                sent = int(f.read())
            with open(tx_path, "rb", buffering=0) as f:
                received = int(f.read())
        except FileNotFoundError:
            raise NetnsError(f"{self!r}: host {host} has no link (not started?)") from None
        return sent, received

    def preexec(self, host: str) -> Callable[[], None]:
        """For subprocess.Popen(preexec_fn=...): enter the host's namespace in the child."""
        path = os.path.join(NETNS_DIR, self.host(host).netns).encode()
        setns = _libc().setns  # resolved here: the child should not load libraries after fork

        def enter() -> None:
            fd = os.open(path, os.O_RDONLY | os.O_CLOEXEC)
            try:
                if setns(fd, _CLONE_NEWNET) != 0:
                    err = ctypes.get_errno()
                    raise OSError(err, os.strerror(err), path.decode())
            finally:
                os.close(fd)

        return enter

    def popen(self, host: str, argv: list[str], **kwargs: Any) -> subprocess.Popen:
        """subprocess.Popen inside the host's namespace (start_new_session=True unless given)."""
        h = self.host(host)
        if h.netns not in self._made_ns:
            raise NetnsError(f"{self!r} is not started: no namespace {h.netns}")
        if "preexec_fn" in kwargs:
            raise TypeError("popen() sets preexec_fn itself; use preexec() with Popen to combine")
        kwargs.setdefault("start_new_session", True)
        proc = subprocess.Popen(argv, preexec_fn=self.preexec(host), **kwargs)
        self._children.append(proc)
        return proc

    def pids(self, host: str) -> list[int]:
        """Every process whose network namespace is this host's."""
        return _pids_in_netns(self.host(host).netns)

    def kill_host(self, host: str) -> int:
        """SIGKILL every process in the host's namespace, wait until gone; return how many."""
        return _kill_in_netns(self.host(host).netns, self._reap)

    def _reap(self) -> None:
        # Our own children would stay zombies (and Popen objects unfinished) until waited for.
        for proc in list(self._children):
            if proc.poll() is not None:
                self._children.remove(proc)


# ---- leftovers --------------------------------------------------------------------------------


def leftovers() -> list[str]:
    """Namespaces and links named by this module whose creating process is gone."""
    links = _our_links()
    live = live_tags(links)
    names = [n for n in sorted(netns.listnetns()) if _NS_RE.match(n)] + sorted(links)
    return [n for n in names if tag_of(n) not in live]


def cleanup_leftovers() -> list[str]:
    """Remove leftovers() (killing processes inside those namespaces); return what was removed."""
    found = leftovers()
    problems: list[str] = []
    namespaces = [n for n in found if _NS_RE.match(n)]
    links = [n for n in found if not _NS_RE.match(n)]
    for name in namespaces:
        try:
            _kill_in_netns(name)
        except NetnsError as exc:
            problems.append(str(exc))
        _remove_netns(name, problems)
    with IPRoute() as ipr:
        # Veth ends before bridges, as stop() does; a veth may already have gone with its namespace.
        for name in sorted(links, key=lambda n: n.endswith("-br")):
            _del_link(ipr, name, problems)
    if problems:
        raise NetnsError("cleaning up leftovers: " + "; ".join(problems))
    return found


def _our_links() -> dict[str, str]:
    """Root-namespace links named by this module -> their alias ("" if none)."""
    links = {
        link.get_attr("IFLA_IFNAME") or "": link.get_attr("IFLA_IFALIAS") or ""
        for link in dump_links()
    }
    return {name: alias for name, alias in links.items() if _LINK_RE.match(name)}


def dump_links() -> list:
    """Every link in the root namespace (pyroute2 messages), retried while the dump is torn.

    The kernel flags a dump that links were added or removed during (another run starting or
    stopping), and pyroute2 raises for it; a fresh dump is then whole.
    """
    for _ in range(20):
        try:
            with IPRoute() as ipr:
                return list(ipr.get_links())
        except NetlinkDumpInterrupted:
            time.sleep(0.01)
    raise NetnsError("the link list kept changing while it was read (20 tries)")


def live_tags(links: dict[str, str] | None = None) -> dict[str, int]:
    """Tag -> pid of the process that made that network and still runs."""
    live: dict[str, int] = {}
    for name, alias in (_our_links() if links is None else links).items():
        m = _LINK_RE.match(name)
        owner = _OWNER_RE.match(alias)
        if m and m["what"] == "br" and owner:
            pid = int(owner["pid"])
            if _start_time(pid) == int(owner["start"]):
                live[m["tag"]] = pid
    return live


# ---- helpers ----------------------------------------------------------------------------------


def _own_bridge(ipr: IPRoute, name: str) -> int:
    """Mark the new bridge as this process's and silence its IPv6; return its index."""
    br = _lookup(ipr, name)
    # pid alone could be reused by a later process; pid + start time names one process.
    ipr.link("set", index=br, ifalias=f"{PREFIX} owner={os.getpid()}:{_start_time(os.getpid())}")
    _disable_ipv6(name)
    return br


def _disable_ipv6(ifname: str) -> None:
    # Only this link's own entry, in the root namespace; absent when the kernel has no IPv6.
    with (
        contextlib.suppress(FileNotFoundError),
        open(f"/proc/sys/net/ipv6/conf/{ifname}/disable_ipv6", "w") as f,
    ):
        f.write("1")


def _start_time(pid: int) -> int | None:
    """The process's start time in clock ticks since boot (field 22 of /proc/PID/stat)."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            stat = f.read()
    except OSError:
        return None
    # The command name (field 2) may hold spaces and parentheses; it ends at the last ')'.
    return int(stat[stat.rindex(b")") + 2 :].split()[19])


def _lookup(ipr: IPRoute, ifname: str) -> int:
    found = ipr.link_lookup(ifname=ifname)
    if not found:
        raise NetnsError(f"no link {ifname}")
    return found[0]


def _del_link(ipr: IPRoute, ifname: str, problems: list[str]) -> None:
    found = ipr.link_lookup(ifname=ifname)
    if not found:
        return  # already gone (a veth goes with its namespace or with its other end)
    try:
        ipr.link("del", index=found[0])
    except NetlinkError as exc:
        if exc.code != errno.ENODEV:
            problems.append(f"deleting link {ifname}: {_one_line(exc)}")


def _remove_netns(name: str, problems: list[str]) -> None:
    if not os.path.exists(os.path.join(NETNS_DIR, name)):
        return
    try:
        netns.remove(name)
    except FileNotFoundError:
        pass
    except OSError as exc:
        problems.append(f"removing namespace {name}: {_one_line(exc)}")


def _netns_id(name: str) -> tuple[int, int] | None:
    try:
        st = os.stat(os.path.join(NETNS_DIR, name))
    except FileNotFoundError:
        return None
    return st.st_dev, st.st_ino


def _pids_in_netns(name: str) -> list[int]:
    target = _netns_id(name)
    if target is None:
        return []
    me = os.getpid()
    found = []
    for entry in os.scandir("/proc"):
        if not entry.name.isdigit():
            continue
        try:
            st = os.stat(f"/proc/{entry.name}/ns/net")
        except OSError:
            continue  # gone, or a zombie (which holds no namespace any more)
        if (st.st_dev, st.st_ino) == target and int(entry.name) != me:
            found.append(int(entry.name))
    return found


def _kill_in_netns(name: str, reap: Callable[[], None] | None = None) -> int:
    """SIGKILL everything in the namespace until nothing is left (a process may still fork)."""
    killed: set[int] = set()
    deadline = time.monotonic() + KILL_WAIT_S
    while True:
        pids = _pids_in_netns(name)
        if not pids:
            return len(killed)
        if time.monotonic() > deadline:
            raise NetnsError(
                f"namespace {name}: {len(pids)} process(es) still alive {KILL_WAIT_S:.0f} s "
                f"after SIGKILL (pids {pids[:5]})"
            )
        for pid in pids:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
            killed.add(pid)
        time.sleep(0.005)
        if reap is not None:
            reap()


@functools.cache
def _libc() -> ctypes.CDLL:
    # Handed to pyroute2 too: without it, its forked helpers look libc up again, which runs
    # `ldconfig -p` from inside the fork.
    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    libc.setns.argtypes = [ctypes.c_int, ctypes.c_int]
    libc.setns.restype = ctypes.c_int
    return libc


@contextlib.contextmanager
def _signals_held() -> Iterator[None]:
    """Hold back signals while pyroute2 forks (netns.create, NetNS): they arrive after.

    pyroute2 runs those calls in a forked child, which it then SIGTERMs. A child that inherited a
    Python handler for SIGTERM or SIGINT (`vpm emulate` has one) would run it and unwind its copy
    of the parent's stack: the `finally` blocks and `with` exits on the way close the asyncio
    event loop it shares with the parent through fork, which takes the parent's netlink socket
    out of their common epoll set (the parent then waits for its reply forever), and they tear
    the network down. With the signals blocked the child only leaves them pending and exits.
    """
    old = signal.pthread_sigmask(signal.SIG_BLOCK, signal.valid_signals())
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    return f"{type(exc).__name__}: {text}"
