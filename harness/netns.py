"""Several hosts on one machine: network namespaces on a switch, with cuts, loss and delay.

One ``Net`` is a small LAN that a test creates and deletes again:

- a **switch** namespace holding a Linux bridge ``br0``;
- one namespace per **host**, with ``lo`` up and ``eth0`` (a veth whose other end is a port of
  ``br0``) at its own address ``10.77.<subnet>.<i>/24``;
- an **observer** port: a veth from the namespace of the test process itself into the switch, at
  ``10.77.<subnet>.254``, so the test's own Zenoh session (``ProcessSite``) sits on the switch side and
  sees every host without being cut, delayed or dropped with them.

Faults, each undone by ``heal`` / ``clear``:

- ``cut(host)``: the host's ``eth0`` goes down (its cable pulled); ``heal(host)`` brings it back;
- ``loss(host, percent)``: nftables drops that share of the packets leaving and/or entering
  ``eth0`` at random (``numgen random``), in an ``inet`` table of the host's namespace;
- ``delay(host, ms)``: a ``harness.delay_relay`` process inside the host, and nftables ``redirect``
  rules there (``nat`` output and prerouting hooks), so that **every** TCP connection the host
  opens to the LAN and every one opened to it goes through the relay, which holds each chunk
  ``ms`` in each direction. The relay marks its own sockets (``SO_MARK``) and the rules skip
  marked packets. Zenoh's gossip cannot route around it: the rules act on addresses, not on
  endpoints in configuration. Only connections opened after ``delay`` are redirected (NAT acts
  on a connection's first packet), so impair a host before starting its processes.

A ``harness.site.ProcessSite`` made with ``net=`` runs the world, the bridge and the agents each in
their own host of such a Net, observed from the switch side.

The LAN's /24 (``NetConfig.subnet``) is claimed for the Net's life: an flock on a file in
``/tmp/odvs-nf-locks`` plus a check that the test process's own namespace has no address in it
(the observer port puts one there). Two Nets at once, from two test runs on one machine, would
otherwise give the root namespace two routes to one /24 and reach the wrong LAN. By default a free
/24 is taken from ``NetConfig.auto_subnets``.

Every name starts with ``NetConfig.prefix`` (``odvs-nf``) and a per-``Net`` suffix; ``down`` deletes
all of it and is safe to call twice or after a half-made ``up``. ``unavailable()`` says why this
cannot run here (not root, no ``ip`` or ``nft``), for ``pytest.skip``.
"""
from __future__ import annotations

import fcntl
import os
import re
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

from runtime.wait import WaitTimeout, wait_until

ROOT = Path(__file__).resolve().parent.parent
LOCK_DIR = Path(tempfile.gettempdir()) / "odvs-nf-locks"


class NetError(RuntimeError):
    """A namespace command failed; the message names the command and what it printed."""


@dataclass(frozen=True)
class NetConfig:
    """Names, addresses and bounds of one test LAN."""

    prefix: str = "odvs-nf"  # every namespace name starts with this
    net16: str = "10.77"  # the /16 this project's network-fault tests own
    subnet: int | None = None  # 10.77.<subnet>.0/24 for this LAN; None: a free one of auto_subnets
    auto_subnets: tuple[int, int] = (100, 199)  # first and last /24 tried (older runs used fixed ones below)
    observer: bool = True  # give the test process an address on the switch (10.77.<subnet>.254)
    observer_index: int = 254
    cmd_timeout_s: float = 10.0  # each ip / nft command
    relay_port: int = 7999  # where a delay relay listens inside its host
    relay_mark: int = 0x77  # SO_MARK of the relay's own connections (the redirect rules skip them)
    relay_ready_s: float = 10.0  # how long to wait for a relay to listen
    # each process gets its own empty /dev/shm (a private mount namespace), as on separate machines:
    # with Zenoh's shared memory on (odvs turns it off: SessionConfig.shared_memory), messages over
    # 3 KB would go through it, past the delay and the loss; this keeps a process started with
    # --shared-memory on honest too
    private_shm: bool = True
    loss_table: str = "odvs_nf_loss"
    delay_table: str = "odvs_nf_delay"

    def __post_init__(self) -> None:
        if self.subnet is not None and not 0 <= self.subnet <= 253:
            raise ValueError(f"NetConfig.subnet: expected 0..253 or None, got {self.subnet}")
        lo, hi = self.auto_subnets
        if not 0 <= lo <= hi <= 253:
            raise ValueError(f"NetConfig.auto_subnets: expected 0 <= first <= last <= 253, got {self.auto_subnets}")
        if not self.prefix.startswith("odvs-nf"):
            raise ValueError(f"NetConfig.prefix: must start with odvs-nf, got {self.prefix!r}")


def unavailable() -> str | None:
    """Why network namespaces cannot be made here, or None when they can."""
    if os.geteuid() != 0:
        return "network namespaces need root"
    for tool in ("ip", "nft"):
        if shutil.which(tool) is None:
            return f"`{tool}` is not installed (iproute2 / nftables)"
    return None


def _check_host(name: str) -> None:
    if not (name.isascii() and name.replace("-", "").isalnum() and 1 <= len(name) <= 12):
        raise ValueError(f"host name: 1-12 characters from [A-Za-z0-9-], got {name!r}")


@dataclass
class _Host:
    name: str
    ns: str
    index: int  # its address is 10.77.<subnet>.<index>
    port: str  # its port on the switch's bridge
    addr: str = ""  # set once up() has claimed the subnet
    relay: subprocess.Popen | None = None
    relay_log: Path | None = None
    faults: set = field(default_factory=set)


class Net:
    """A switch and ``hosts`` (names), all in namespaces named ``<prefix><suffix>-<host>``."""

    def __init__(self, hosts: list[str], suffix: str, cfg: NetConfig = NetConfig(), workdir: Path | None = None):
        if len(set(hosts)) != len(hosts) or not hosts or len(hosts) > 200:
            raise ValueError(f"hosts: 1-200 distinct names, got {hosts!r}")
        for h in hosts:
            _check_host(h)
        if not (suffix.isascii() and suffix.isalnum() and 1 <= len(suffix) <= 10):
            raise ValueError(f"suffix: 1-10 letters or digits, got {suffix!r}")
        self.cfg = cfg
        self.suffix = suffix
        self._own_workdir = workdir is None  # deleted again in down()
        self.workdir = Path(workdir) if workdir else Path("/tmp") / f"{cfg.prefix}{suffix}"
        self.switch = f"{cfg.prefix}{suffix}-sw"
        self.hosts = {h: _Host(h, f"{cfg.prefix}{suffix}-{h}", i, f"p{i}") for i, h in enumerate(hosts, start=1)}
        self.subnet: int | None = None  # claimed by up()
        self.observer_addr: str | None = None
        self._observer_if = f"nfo{suffix}"[:15]  # in the test process's namespace
        self._made: list[str] = []
        self._lock = None  # the open, flocked file that holds the subnet

    # --- commands --------------------------------------------------------------------------------
    def _run(self, argv: list[str], check: bool = True, input: str | None = None) -> subprocess.CompletedProcess:
        try:
            r = subprocess.run(argv, capture_output=True, text=True, timeout=self.cfg.cmd_timeout_s, input=input)
        except subprocess.TimeoutExpired:
            raise NetError(f"{' '.join(argv)}: no answer within {self.cfg.cmd_timeout_s} s") from None
        if check and r.returncode != 0:
            raise NetError(f"{' '.join(argv)}: exit {r.returncode}: {r.stderr.strip()}")
        return r

    def _ip(self, *args: str) -> None:
        self._run(["ip", *args])

    def _add_ns(self, ns: str) -> None:
        """A new namespace without IPv6: only the test's own IPv4 traffic crosses its links (no
        link-local neighbour and multicast-listener chatter in the loss counters)."""
        self._ip("netns", "add", ns)
        self._made.append(ns)
        for scope in ("all", "default"):
            self._run(["ip", "netns", "exec", ns, "sysctl", "-qw", f"net.ipv6.conf.{scope}.disable_ipv6=1"])

    def nft(self, host: str, script: str) -> None:
        """Load an nftables script (``nft -f -``) in the host's namespace."""
        self._run(["ip", "netns", "exec", self.ns(host), "nft", "-f", "-"], input=script)

    # --- the subnet ----------------------------------------------------------------------------
    def _subnets_in_use(self) -> set[int]:
        """The /24s of net16 with an address in this (the test process's) namespace."""
        out = self._run(["ip", "-o", "-4", "addr", "show"], check=False).stdout
        return {int(n) for n in re.findall(rf"inet {re.escape(self.cfg.net16)}\.(\d+)\.", out)}

    def _claim_subnet(self) -> int:
        LOCK_DIR.mkdir(exist_ok=True)
        lo, hi = self.cfg.auto_subnets
        wanted = [self.cfg.subnet] if self.cfg.subnet is not None else list(range(lo, hi + 1))
        for n in wanted:
            f = open(LOCK_DIR / f"{self.cfg.net16}.{n}.lock", "w")
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:  # another Net of this machine holds it
                f.close()
                continue
            if self.cfg.observer and n in self._subnets_in_use():  # a Net that takes no lock holds it
                f.close()
                continue
            self._lock = f
            return n
        raise NetError(f"no free subnet: {self.cfg.net16}.{wanted[0]}-{wanted[-1]}.0/24 are all in use on this machine")

    def _release_subnet(self) -> None:
        if self._lock is not None:
            self._lock.close()  # closing the file releases its flock
            self._lock = None

    # --- life ------------------------------------------------------------------------------------
    def up(self) -> "Net":
        self.workdir.mkdir(parents=True, exist_ok=True)
        self.subnet = self._claim_subnet()
        base = f"{self.cfg.net16}.{self.subnet}"
        for h in self.hosts.values():
            h.addr = f"{base}.{h.index}"
        self.observer_addr = f"{base}.{self.cfg.observer_index}" if self.cfg.observer else None
        try:
            self._add_ns(self.switch)
            self._ip("-n", self.switch, "link", "add", "br0", "type", "bridge")
            self._ip("-n", self.switch, "link", "set", "br0", "up")
            for h in self.hosts.values():
                self._add_ns(h.ns)
                self._ip("link", "add", "name", "eth0", "netns", h.ns, "type", "veth", "peer", "name", h.port,
                         "netns", self.switch)
                self._ip("-n", h.ns, "link", "set", "lo", "up")
                self._ip("-n", h.ns, "addr", "add", f"{h.addr}/24", "dev", "eth0")
                self._ip("-n", h.ns, "link", "set", "eth0", "up")
                self._ip("-n", self.switch, "link", "set", h.port, "master", "br0")
                self._ip("-n", self.switch, "link", "set", h.port, "up")
            if self.observer_addr:
                self._ip("link", "add", "name", self._observer_if, "type", "veth", "peer", "name", "obs",
                         "netns", self.switch)
                self._ip("-n", self.switch, "link", "set", "obs", "master", "br0")
                self._ip("-n", self.switch, "link", "set", "obs", "up")
                self._ip("addr", "add", f"{self.observer_addr}/24", "dev", self._observer_if)
                self._ip("link", "set", self._observer_if, "up")
        except BaseException:
            self.down()
            raise
        return self

    def down(self) -> None:
        """Stop the relays this Net started (by PID) and delete every namespace and link it made."""
        for h in self.hosts.values():
            self._stop_relay(h)
        if self.observer_addr:
            self._run(["ip", "link", "del", self._observer_if], check=False)
        for ns in reversed(self._made):
            self._run(["ip", "netns", "del", ns], check=False)
        self._made = []
        self._release_subnet()
        if self._own_workdir:
            shutil.rmtree(self.workdir, ignore_errors=True)

    def __enter__(self) -> "Net":
        return self.up()

    def __exit__(self, *exc) -> None:
        self.down()

    # --- hosts -----------------------------------------------------------------------------------
    def _host(self, host: str) -> _Host:
        try:
            return self.hosts[host]
        except KeyError:
            raise ValueError(f"unknown host {host!r}; this net has {', '.join(self.hosts)}") from None

    def ns(self, host: str) -> str:
        return self._host(host).ns

    def addr(self, host: str) -> str:
        h = self._host(host)
        if not h.addr:
            raise NetError("the Net is not up: its addresses are known once up() has claimed a subnet")
        return h.addr

    def exec_prefix(self, host: str) -> list[str]:
        """``ip netns exec NS``: it execs the command, so the PID stays the process's."""
        return ["ip", "netns", "exec", self.ns(host)]

    def run(self, host: str, argv: list[str], **popen_kw) -> subprocess.Popen:
        """Start ``argv`` inside ``host``. The caller ends it by its PID (``Popen``): ``ip netns
        exec``, ``unshare`` and ``sh -c 'exec ...'`` all exec, so the PID is the process's."""
        if self.cfg.private_shm:
            argv = ["unshare", "--mount", "--propagation", "private", "sh", "-c",
                    'mount -t tmpfs -o size=64m tmpfs /dev/shm && exec "$@"', "sh", *argv]
        return subprocess.Popen([*self.exec_prefix(host), *argv], **popen_kw)

    def python(self, host: str, args: list[str], log: Path, env: dict | None = None) -> subprocess.Popen:
        """``python ARGS`` of this venv inside ``host``, stdout and stderr to ``log``, repo on the path."""
        env = dict(os.environ if env is None else env)
        env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
        env["PYTHONUNBUFFERED"] = "1"
        with open(log, "a") as f:  # the child holds its own descriptor
            return self.run(host, [sys.executable, *args], stdout=f, stderr=subprocess.STDOUT, cwd=str(ROOT), env=env)

    # --- faults ----------------------------------------------------------------------------------
    def cut(self, host: str) -> None:
        """Pull the host's cable: its ``eth0`` goes down; nothing it sends or is sent arrives."""
        self._ip("-n", self.ns(host), "link", "set", "eth0", "down")
        self._host(host).faults.add("cut")

    def heal(self, host: str) -> None:
        self._ip("-n", self.ns(host), "link", "set", "eth0", "up")
        self._host(host).faults.discard("cut")

    def _exempt(self, exempt: tuple[str, ...], field_: str) -> str:
        """An nftables match that leaves traffic with these hosts alone (empty when none)."""
        if not exempt:
            return ""
        return f"ip {field_} != {{ {', '.join(self.addr(h) for h in exempt)} }} "

    def loss(self, host: str, percent: float, direction: str = "both", exempt: tuple[str, ...] = ()) -> None:
        """Drop ``percent`` % of the packets leaving (``out``), entering (``in``) or both, on
        ``eth0``, at random (nftables ``numgen random``; resolution 0.1 %). Packets to or from the
        ``exempt`` hosts are never dropped."""
        if not 0 <= percent <= 100:
            raise ValueError(f"loss: percent in [0, 100], got {percent!r}")
        if direction not in ("in", "out", "both"):
            raise ValueError(f"loss: direction in, out or both, got {direction!r}")
        h, t = self._host(host), self.cfg.loss_table
        per_mille = int(round(percent * 10))
        rules = []
        if direction in ("out", "both"):
            rules.append(f"chain out {{ type filter hook output priority 0; "
                         f"oifname \"eth0\" {self._exempt(exempt, 'daddr')}"
                         f"numgen random mod 1000 < {per_mille} counter drop; }}")
        if direction in ("in", "both"):
            rules.append(f"chain in {{ type filter hook input priority 0; "
                         f"iifname \"eth0\" {self._exempt(exempt, 'saddr')}"
                         f"numgen random mod 1000 < {per_mille} counter drop; }}")
        self._clear_table(host, "inet", t)
        self.nft(host, f"table inet {t} {{\n" + "\n".join(rules) + "\n}\n")
        h.faults.add("loss")

    def dropped(self, host: str) -> int:
        """Packets the loss rules of ``host`` dropped so far."""
        r = self._run(["ip", "netns", "exec", self.ns(host), "nft", "list", "table", "inet", self.cfg.loss_table],
                      check=False)
        return sum(int(w.split()[0]) for w in r.stdout.split("packets ")[1:]) if r.returncode == 0 else 0

    def delay(self, host: str, delay_ms: float, jitter_ms: float = 0.0, exempt: tuple[str, ...] = ()) -> None:
        """Put every TCP connection to or from ``host`` through a relay that adds ``delay_ms``
        (+- ``jitter_ms``) in each direction (see the module docstring); connections with the
        ``exempt`` hosts stay direct."""
        h, c = self._host(host), self.cfg
        self._stop_relay(h)
        h.relay_log = self.workdir / f"relay-{host}.log"
        h.relay_log.write_text("")
        h.relay = self.python(host, ["-m", "harness.delay_relay", "--listen", f"0.0.0.0:{c.relay_port}", "--to",
                                     "original", "--delay-ms", str(delay_ms), "--jitter-ms", str(jitter_ms),
                                     "--mark", str(c.relay_mark)], h.relay_log)
        relay = h.relay
        try:  # its ready line, or its exit
            wait_until(lambda: "relay: listening" in h.relay_log.read_text() or relay.poll() is not None,
                       c.relay_ready_s, f"the delay relay in {host} to listen")
        except WaitTimeout:
            pass
        if "relay: listening" not in h.relay_log.read_text():
            log = h.relay_log.read_text()
            self._stop_relay(h)
            raise NetError(f"the delay relay in {host} did not start within {c.relay_ready_s:g} s: {log[-500:]}")
        net = f"{c.net16}.{self.subnet}.0/24"
        self._clear_table(host, "ip", c.delay_table)
        self.nft(host, f"""table ip {c.delay_table} {{
  chain out {{ type nat hook output priority -100;
    meta mark != {c.relay_mark} ip daddr {net} ip daddr != {h.addr} {self._exempt(exempt, "daddr")}tcp dport != {c.relay_port} redirect to :{c.relay_port}; }}
  chain pre {{ type nat hook prerouting priority -100;
    iifname "eth0" ip daddr {h.addr} {self._exempt(exempt, "saddr")}tcp dport != {c.relay_port} redirect to :{c.relay_port}; }}
}}
""")
        h.faults.add("delay")

    def relayed(self, host: str) -> list[tuple[str, str]]:
        """(source, destination) of every connection the host's relay forwarded so far."""
        h = self._host(host)
        if h.relay_log is None or not h.relay_log.exists():
            return []
        out = []
        for line in h.relay_log.read_text().splitlines():
            if line.startswith("relay: conn ") and " -> " in line:
                src, dst = line[len("relay: conn "):].split(" -> ", 1)
                out.append((src.strip(), dst.strip()))
        return out

    def clear(self, host: str) -> None:
        """Undo ``loss`` and ``delay`` on the host (a cut is undone by ``heal``)."""
        h = self._host(host)
        self._clear_table(host, "inet", self.cfg.loss_table)
        self._clear_table(host, "ip", self.cfg.delay_table)
        self._stop_relay(h)
        h.faults -= {"loss", "delay"}

    def _clear_table(self, host: str, family: str, table: str) -> None:
        self._run(["ip", "netns", "exec", self.ns(host), "nft", "delete", "table", family, table], check=False)

    def _stop_relay(self, h: _Host) -> None:
        if h.relay is not None:
            if h.relay.poll() is None:
                h.relay.terminate()
                try:
                    h.relay.wait(timeout=5)
                except subprocess.TimeoutExpired:
                    h.relay.kill()
                    h.relay.wait(timeout=5)
            h.relay = None


def leftovers(prefix: str = NetConfig.prefix) -> list[str]:
    """Namespaces with this prefix that exist now (a test asserts it left none)."""
    r = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True, timeout=10)
    return [line.split()[0] for line in r.stdout.splitlines() if line.startswith(prefix)]

