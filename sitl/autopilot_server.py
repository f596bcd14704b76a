"""`companion autopilot` / `python -m sitl.autopilot_server`: the simulated autopilot as a
real-time process on a socket, reached with the same connection strings as a real SITL.

Defaults copy the real ones: PX4 sends to the companion's UDP port 14540
(`udpout:127.0.0.1:14540`; the companion listens with `udpin:0.0.0.0:14540` and its replies
come back to this socket); ArduPilot is a TCP server on 5760 (`tcpin:0.0.0.0:5760`; the
companion connects with `tcp:127.0.0.1:5760`; a new client replaces a lost one). The process
clock (monotonic, from start) is the only clock; everything else is `SimAutopilot`.
One line per event goes to stderr; the truth log (JSON) is written at exit, SIGTERM or SIGINT.
"""

from __future__ import annotations

import argparse
import json
import os
import select
import signal
import socket
import sys
import time
from pathlib import Path

from sitl.autopilot import SimAutopilot
from sitl.scenario import get_scenario

DEFAULT_URLS = {"px4": "udpout:127.0.0.1:14540", "ardupilot": "tcpin:0.0.0.0:5760"}
_RECV_BYTES = 65536


def _host_port(spec: str) -> tuple[str, int]:
    host, _, port = spec.rpartition(":")
    if not host or not port.isdigit():
        raise ValueError(f"expected HOST:PORT, got {spec!r}")
    return host, int(port)


class _Udp:
    """udpout: send to a fixed peer from an ephemeral port; udpin/udp: bind, reply to the last
    sender (as pymavlink does)."""

    def __init__(self, kind: str, host: str, port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        self.fixed_peer = kind == "udpout"
        if self.fixed_peer:
            self.peer: tuple[str, int] | None = (host, port)
        else:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self.sock.bind((host, port))
            self.peer = None

    def fds(self) -> list[socket.socket]:
        return [self.sock]

    def readable(self, ready: list) -> list[bytes]:
        out = []
        while True:
            try:
                data, addr = self.sock.recvfrom(_RECV_BYTES)
            except (BlockingIOError, InterruptedError):
                return out
            except OSError:  # ICMP port unreachable from a peer that is not up yet
                return out
            if not self.fixed_peer:
                self.peer = addr
            out.append(data)

    def send(self, data: bytes) -> None:
        if self.peer is None:
            return
        try:
            self.sock.sendto(data, self.peer)
        except OSError:
            pass  # nobody listening yet: a real autopilot keeps sending too

    def close(self) -> None:
        self.sock.close()


class _TcpServer:
    """tcpin: listen; one client at a time, a new connection replaces the old one."""

    def __init__(self, host: str, port: int) -> None:
        self.listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.listener.bind((host, port))
        self.listener.listen(1)
        self.listener.setblocking(False)
        self.client: socket.socket | None = None
        self.on_event = lambda text: None

    def fds(self) -> list[socket.socket]:
        return [self.listener] + ([self.client] if self.client else [])

    def readable(self, ready: list) -> list[bytes]:
        if self.listener in ready:
            try:
                conn, addr = self.listener.accept()
            except OSError:
                conn = None
            if conn is not None:
                self._drop()
                conn.setblocking(False)
                conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                self.client = conn
                self.on_event(f"client connected from {addr[0]}:{addr[1]}")
        out = []
        while self.client is not None:
            try:
                data = self.client.recv(_RECV_BYTES)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                data = b""
            if not data:
                self.on_event("client disconnected")
                self._drop()
                break
            out.append(data)
        return out

    def send(self, data: bytes) -> None:
        if self.client is None:
            return
        try:
            self.client.sendall(data)
        except (BlockingIOError, InterruptedError):
            pass  # a slow client loses telemetry rather than stalling the physics
        except OSError:
            self.on_event("client lost")
            self._drop()

    def _drop(self) -> None:
        if self.client is not None:
            self.client.close()
            self.client = None

    def close(self) -> None:
        self._drop()
        self.listener.close()


def open_link(url: str):
    kind, _, rest = url.partition(":")
    host, port = _host_port(rest)
    if kind in ("udpout", "udpin", "udp"):
        return _Udp(kind, host, port)
    if kind == "tcpin":
        return _TcpServer(host, port)
    raise ValueError(f"unsupported url {url!r} (udpout:, udpin:, udp:, tcpin:)")


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="companion autopilot", description=__doc__.split("\n\n")[0])
    ap.add_argument("--flavour", choices=("px4", "ardupilot"), default="px4")
    ap.add_argument("--url", help="link (default px4: udpout:127.0.0.1:14540, ardupilot: tcpin:0.0.0.0:5760)")
    ap.add_argument("--scenario", help="scenario name (sitl.scenario), e.g. head-on")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--rate-hz", type=float, default=200.0, help="physics rate (100-200 Hz)")
    ap.add_argument("--cp-dist", type=float, default=0.0, help="collision prevention distance, m (0 = off)")
    ap.add_argument("--cp-real-modes", action="store_true",
                    help="collision prevention only where the real autopilot does it (PX4 POSCTL, "
                         "ArduPilot GUIDED/LOITER), not in missions and offboard")
    ap.add_argument("--velocity-tracking", type=float, default=1.0,
                    help="steady speed / commanded speed for velocity setpoints (PX4 SIH: ~0.875)")
    ap.add_argument("--sysid", type=int, default=1)
    ap.add_argument("--compid", type=int, default=1)
    ap.add_argument("--truth-log", type=Path, help="write the truth JSON here at exit")
    ap.add_argument("--duration", type=float, help="stop after this many seconds")
    ap.add_argument("--signing-key", help="MAVLink 2 signing: 64 hex digits, or a passphrase (SHA-256)")
    ap.add_argument("--signing-link-id", type=int, default=0)
    ap.add_argument("--allow-unsigned", action="store_true", help="with signing, accept unsigned too")
    return ap


def _signing(args) -> dict:
    """SimAutopilot signing keywords; the wall clock is read here, at the process boundary."""
    if not args.signing_key:
        return {}
    key: bytes | str = args.signing_key
    if len(key) == 64 and all(c in "0123456789abcdefABCDEF" for c in key):
        key = bytes.fromhex(key)
    return {"signing_key": key, "signing_link_id": args.signing_link_id,
            "signing_wall_t0_s": time.time(), "allow_unsigned": args.allow_unsigned}


def truth_log(sim: SimAutopilot) -> dict:
    boot = sim.boot_t_ns
    return {
        "summary": sim.truth_summary(),
        "host": [[(t - boot) / 1e9, n, e, d] for t, n, e, d in sim.truth.host],
        "intruders": [[(t - boot) / 1e9, pos] for t, pos in sim.truth.intruders],
        "events": [[(t - boot) / 1e9, text] for t, text in sim.truth.events],
    }


def _write_json(path: Path, data: dict) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data))
    os.replace(tmp, path)


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if not 1.0 <= args.rate_hz <= 1000.0:
        print("autopilot: --rate-hz must be within 1..1000", file=sys.stderr)
        return 2
    tag = f"autopilot[{args.flavour}]"

    def log(text: str) -> None:
        print(f"{tag} {text}", file=sys.stderr, flush=True)

    try:
        scenario = get_scenario(args.scenario, args.seed) if args.scenario else None
        sim = SimAutopilot(flavour=args.flavour, scenario=scenario, sysid=args.sysid, compid=args.compid,
                           cp_dist_m=args.cp_dist, cp_in_all_modes=not args.cp_real_modes,
                           physics_rate_hz=args.rate_hz, velocity_tracking=args.velocity_tracking,
                           **_signing(args))
        url = args.url or DEFAULT_URLS[args.flavour]
        link = open_link(url)
    except (ValueError, OSError) as err:
        log(f"cannot start: {err}")
        return 2
    if hasattr(link, "on_event"):
        link.on_event = log
    stop = {"why": ""}

    def on_signal(signum, frame) -> None:
        stop["why"] = signal.Signals(signum).name

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    log(f"up on {url}, scenario={args.scenario or '-'} cp_dist={args.cp_dist}")
    try:
        _run(sim, link, args, stop, log)
    finally:
        link.close()
        if args.truth_log is not None:
            try:
                _write_json(args.truth_log, truth_log(sim))
            except OSError as err:
                log(f"cannot write truth log: {err}")
        log(f"stopped ({stop['why'] or 'done'}); {json.dumps(sim.truth_summary())}")
    return 0


def _run(sim: SimAutopilot, link, args, stop: dict, log) -> None:
    period_ns = int(1e9 / args.rate_hz)
    t0 = time.monotonic_ns()
    next_tick = t0
    end = None if args.duration is None else t0 + int(args.duration * 1e9)
    while not stop["why"]:
        now = time.monotonic_ns()
        if end is not None and now >= end:
            break
        timeout = max(0.0, (next_tick - now) / 1e9)
        try:
            ready, _, _ = select.select(link.fds(), [], [], timeout)
        except (OSError, ValueError):
            ready = []
        for data in link.readable(ready):
            sim.feed(data, time.monotonic_ns() - t0)
        now = time.monotonic_ns()
        if now < next_tick:
            continue
        for pkt in sim.step(now - t0):
            link.send(pkt)
        for line in sim.drain_events():
            log(line)
        next_tick += period_ns
        if next_tick <= now:
            next_tick = now + period_ns  # fell behind: skip, do not burst


if __name__ == "__main__":
    sys.exit(main())
