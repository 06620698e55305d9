"""A small TCP forwarder that holds every chunk for a delay, in each direction, keeping order.

This kernel has no netem qdisc, so delay (and jitter) is added in user space. Run it with::

    python -m harness.delay_relay --listen 0.0.0.0:7999 --to 10.77.0.2:7447 --delay-ms 100 [--jitter-ms J]

Each chunk read from one side is written to the other side ``delay`` (plus a uniform jitter in
[-J, +J]) after it was read, never before an earlier chunk of the same direction: an added delay
of 100 ms in each direction adds 200 ms to a round trip.

``--to original`` makes it a transparent relay: the destination of each accepted connection is the
one its client asked for before an nftables ``redirect`` rule sent it here (``SO_ORIGINAL_DST``).
``--mark N`` sets ``SO_MARK`` on the relay's own outgoing connections, so the redirect rule can
leave them alone. ``harness.netns.Net.delay`` uses both to put every TCP connection to or from one
namespace through the relay, whatever addresses Zenoh's gossip hands out.

The relay prints one line per connection (``relay: conn SRC -> DST``) on stderr, so a test can
show which links went through it, and ``relay: listening ...`` once it accepts connections.
"""
from __future__ import annotations

import argparse
import asyncio
import random
import socket
import struct
import sys
import time
from dataclasses import dataclass

SO_ORIGINAL_DST = 80  # linux/netfilter_ipv4.h


class RelayConfigError(ValueError):
    """A refused relay setting; the message names the option."""


@dataclass(frozen=True)
class RelayConfig:
    """One relay: where it listens, where it forwards, and what it holds back."""

    listen_host: str = "127.0.0.1"
    listen_port: int = 0
    to_host: str | None = None  # None: the connection's original destination (transparent mode)
    to_port: int = 0
    delay_ms: float = 100.0  # added to each direction
    jitter_ms: float = 0.0  # uniform in [-jitter, +jitter], order kept
    mark: int = 0  # SO_MARK of the relay's outgoing sockets (0: none)
    chunk_bytes: int = 65536  # largest read at once
    connect_timeout_s: float = 5.0  # upstream connect bound
    seed: int = 0  # jitter random generator

    def __post_init__(self) -> None:
        if not 0 <= self.listen_port <= 65535:
            raise RelayConfigError(f"--listen: port must be in 0..65535, got {self.listen_port}")
        if self.to_host is not None and not 1 <= self.to_port <= 65535:
            raise RelayConfigError(f"--to: port must be in 1..65535, got {self.to_port}")
        if not self.delay_ms >= 0:
            raise RelayConfigError(f"--delay-ms: must be >= 0, got {self.delay_ms}")
        if not 0 <= self.jitter_ms <= self.delay_ms:
            raise RelayConfigError(f"--jitter-ms: must be in [0, delay], got {self.jitter_ms}")
        if not 0 <= self.mark < 2**32:
            raise RelayConfigError(f"--mark: must be a 32-bit unsigned int, got {self.mark}")
        if self.chunk_bytes < 1 or self.connect_timeout_s <= 0:
            raise RelayConfigError("chunk_bytes and connect_timeout_s must be positive")


def parse_hostport(text: str, option: str) -> tuple[str, int]:
    """``HOST:PORT`` -> (host, port); a ``RelayConfigError`` naming the option otherwise."""
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit():
        raise RelayConfigError(f"{option}: expected HOST:PORT, got {text!r}")
    return host, int(port)


def hold_until(now: float, previous_due: float, delay_s: float, jitter_s: float, rng: random.Random) -> float:
    """When a chunk read at ``now`` may be written: after the delay (with jitter), never before
    the chunk read before it (so jitter does not reorder the byte stream)."""
    jitter = rng.uniform(-jitter_s, jitter_s) if jitter_s > 0 else 0.0
    return max(now + delay_s + jitter, previous_due)


def original_destination(sock: socket.socket) -> tuple[str, int]:
    """The address a redirected connection was sent to before NAT (Linux, IPv4)."""
    raw = sock.getsockopt(socket.SOL_IP, SO_ORIGINAL_DST, 16)
    port, addr = struct.unpack_from("!2xH4s", raw)
    return socket.inet_ntoa(addr), port


async def _pump(reader: asyncio.StreamReader, writer: asyncio.StreamWriter, cfg: RelayConfig,
                rng: random.Random) -> None:
    """Copy one direction: a reader task stamps each chunk with its due time; this task writes
    them in order when due. EOF is passed on after the last chunk."""
    queue: asyncio.Queue = asyncio.Queue()
    delay_s, jitter_s = cfg.delay_ms / 1000.0, cfg.jitter_ms / 1000.0

    async def read() -> None:
        due = 0.0
        try:
            while True:
                data = await reader.read(cfg.chunk_bytes)
                if not data:
                    break
                due = hold_until(time.monotonic(), due, delay_s, jitter_s, rng)
                queue.put_nowait((due, data))
        except (ConnectionError, OSError):
            pass
        queue.put_nowait((0.0, b""))

    reading = asyncio.create_task(read())
    try:
        while True:
            due, data = await queue.get()
            if not data:
                if writer.can_write_eof():
                    writer.write_eof()
                break
            wait = due - time.monotonic()
            if wait > 0:
                await asyncio.sleep(wait)
            writer.write(data)
            await writer.drain()
    except (ConnectionError, OSError):
        pass
    finally:
        reading.cancel()


async def _open_upstream(host: str, port: int, cfg: RelayConfig):
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    try:
        if cfg.mark:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_MARK, cfg.mark)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.setblocking(False)
        await asyncio.wait_for(asyncio.get_running_loop().sock_connect(sock, (host, port)), cfg.connect_timeout_s)
    except BaseException:
        sock.close()
        raise
    return await asyncio.open_connection(sock=sock)


async def _serve_one(reader, writer, cfg: RelayConfig, rng: random.Random) -> None:
    sock = writer.get_extra_info("socket")
    peer = writer.get_extra_info("peername")
    try:
        host, port = (cfg.to_host, cfg.to_port) if cfg.to_host is not None else original_destination(sock)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        up_reader, up_writer = await _open_upstream(host, port, cfg)
    except (OSError, asyncio.TimeoutError) as exc:
        print(f"relay: conn {peer[0]}:{peer[1]} refused upstream: {exc}", file=sys.stderr, flush=True)
        writer.close()
        return
    print(f"relay: conn {peer[0]}:{peer[1]} -> {host}:{port}", file=sys.stderr, flush=True)
    try:
        await asyncio.gather(_pump(reader, up_writer, cfg, rng), _pump(up_reader, writer, cfg, rng))
    finally:
        for w in (writer, up_writer):
            w.close()


async def serve(cfg: RelayConfig, ready=None) -> None:
    """Run the relay until cancelled; ``ready(port)`` is called once it listens."""
    rng = random.Random(cfg.seed)
    server = await asyncio.start_server(lambda r, w: _serve_one(r, w, cfg, rng), cfg.listen_host, cfg.listen_port,
                                        reuse_address=True)
    port = server.sockets[0].getsockname()[1]
    if ready is not None:
        ready(port)
    async with server:
        await server.serve_forever()


def config_from_args(argv: list[str] | None = None) -> RelayConfig:
    p = argparse.ArgumentParser(prog="python -m harness.delay_relay", description=__doc__.split("\n\n")[0])
    p.add_argument("--listen", required=True, help="HOST:PORT to accept connections on")
    p.add_argument("--to", required=True, help="HOST:PORT to forward to, or 'original' (transparent, after a redirect)")
    p.add_argument("--delay-ms", type=float, default=100.0, help="added to each direction (default 100)")
    p.add_argument("--jitter-ms", type=float, default=0.0, help="uniform +-J ms, order kept (default 0)")
    p.add_argument("--mark", type=lambda s: int(s, 0), default=0, help="SO_MARK of outgoing sockets")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    lh, lp = parse_hostport(a.listen, "--listen")
    th, tp = (None, 0) if a.to == "original" else parse_hostport(a.to, "--to")
    return RelayConfig(listen_host=lh, listen_port=lp, to_host=th, to_port=tp, delay_ms=a.delay_ms,
                       jitter_ms=a.jitter_ms, mark=a.mark, seed=a.seed)


def main(argv: list[str] | None = None) -> int:
    try:
        cfg = config_from_args(argv)
    except RelayConfigError as exc:
        print(f"delay_relay: {exc}", file=sys.stderr)
        return 2
    where = f"{cfg.to_host}:{cfg.to_port}" if cfg.to_host else "original destination"

    def ready(port: int) -> None:
        print(f"relay: listening {cfg.listen_host}:{port} -> {where}, delay {cfg.delay_ms:g} ms "
              f"jitter {cfg.jitter_ms:g} ms", file=sys.stderr, flush=True)

    try:
        asyncio.run(serve(cfg, ready))
    except KeyboardInterrupt:
        pass
    return 0


if __name__ == "__main__":
    import signal

    signal.signal(signal.SIGTERM, signal.default_int_handler)  # SIGTERM ends it like Ctrl-C
    sys.exit(main())
