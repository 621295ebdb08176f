"""How much this machine stretches fixed work: the floor under any latency goal (jax-free).

Run ``python bench/host_jitter.py`` (600 repetitions a row; ``--quick``: 60, a CI smoke).

A latency goal such as issue 17's "p99 overhead <= 5 ms per ``drive`` call" is read on a VM
whose two virtual CPUs the hypervisor shares with other guests. This bench measures what the
host alone does to a fixed amount of work, with nothing of eco_jax, grpc or jax loaded:

- "fixed CPU work": a pure-Python arithmetic loop calibrated to about 5 ms (the test driver's
  own ``drive`` takes about that), timed back to back and with an idle gap of 5 ms before each
  repetition (as between ``drive`` calls, when the virtual CPU halts);
- "TCP round trip": a 1,500-byte frame to a server process and back over loopback TCP, the
  server answering at once or after the same 5 ms of fixed work; directly, and through a
  forwarder process that relays the bytes (the least any proxy can do); the paired rows are
  the per-call difference, as ``bench/serve_latency.py`` reads the proxy's overhead.

The last column is the machine's steal and idle time over each row (``_host.py``; "-" for a
row shorter than the counters' resolution). Every row is
the host's, not the project's: where the fixed-work p99 is twice its p50, a paired p99 of two
calls that each hold such work cannot resolve a few milliseconds of overhead.
"""

import argparse
import datetime
import multiprocessing as mp
import os
import platform
import socket
import struct
import sys
import threading
import time

import numpy as np
from _host import cpu_model, cpu_times, shares

WORK_MS = 5.0


def _spin(n: int) -> int:
    s = 0
    for i in range(n):
        s += i * i
    return s


def _calibrate(ms: float) -> int:
    """Loop count that takes about `ms` on this machine now (the median of 5 timings)."""
    n = 1000
    while True:
        t = time.perf_counter()
        _spin(n)
        if time.perf_counter() - t > ms * 1e-3 / 4:
            break
        n *= 2
    ts = []
    for _ in range(5):
        t = time.perf_counter()
        _spin(n)
        ts.append(time.perf_counter() - t)
    return max(1, int(n * ms * 1e-3 / float(np.median(ts))))


def _recv_exact(conn: socket.socket, size: int) -> bytes:
    buf = bytearray()
    while len(buf) < size:
        chunk = conn.recv(size - len(buf))
        if not chunk:
            raise EOFError
        buf += chunk
    return bytes(buf)


def _recv(conn: socket.socket) -> bytes:
    return _recv_exact(conn, struct.unpack("!I", _recv_exact(conn, 4))[0])


def _send(conn: socket.socket, payload: bytes) -> None:
    conn.sendall(struct.pack("!I", len(payload)) + payload)


def _listen(ports) -> socket.socket:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen(8)
    ports.put(s.getsockname()[1])
    return s


def _connect(port: int) -> socket.socket:
    c = socket.create_connection(("127.0.0.1", port))
    c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return c


def _server(ports, loops: int) -> None:
    """Echo each frame, after `loops` of fixed work (0: at once); a thread per connection."""
    listener = _listen(ports)

    def serve(conn):
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        try:
            while True:
                payload = _recv(conn)
                if loops:
                    _spin(loops)
                _send(conn, payload)
        except (EOFError, OSError):
            pass

    while True:
        conn, _ = listener.accept()
        threading.Thread(target=serve, args=(conn,), daemon=True).start()


def _forwarder(upstream: int, ports) -> None:
    """Relay each frame to `upstream` and its answer back: one connection each way."""
    listener = _listen(ports)
    conn, _ = listener.accept()
    conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    up = _connect(upstream)
    try:
        while True:
            _send(up, _recv(conn))
            _send(conn, _recv(up))
    except (EOFError, OSError):
        pass


def _stats(ms) -> str:
    ms = np.asarray(ms)
    return (
        f"{np.percentile(ms, 50):.2f} | {np.percentile(ms, 90):.2f} | "
        f"{np.percentile(ms, 99):.2f} | {ms.max():.2f}"
    )


def _row(label: str, ms, cpu: tuple[float, float]) -> None:
    share = "-" if np.isnan(cpu[0]) else f"{cpu[0]:.1f} / {cpu[1]:.1f}"
    print(f"| {label} | {len(ms)} | {_stats(ms)} | {share} |", flush=True)


def fixed_work(reps: int, loops: int, gap_ms: float) -> list[float]:
    ts = []
    for _ in range(reps):
        if gap_ms:
            time.sleep(gap_ms * 1e-3)
        t = time.perf_counter()
        _spin(loops)
        ts.append((time.perf_counter() - t) * 1e3)
    return ts


def round_trips(reps: int, loops: int) -> tuple[list[float], list[float], tuple[float, float]]:
    """Direct and forwarded round trips, interleaved (alternating order); and the CPU shares."""
    ctx = mp.get_context("spawn")
    ports = ctx.Queue()
    server = ctx.Process(target=_server, args=(ports, loops), daemon=True)
    server.start()
    server_port = ports.get(timeout=60)
    forwarder = ctx.Process(target=_forwarder, args=(server_port, ports), daemon=True)
    forwarder.start()
    forwarder_port = ports.get(timeout=60)
    conns = [_connect(server_port), _connect(forwarder_port)]
    payload = os.urandom(1500)
    times: list[list[float]] = [[], []]
    try:
        for k in range(20 + reps):  # 20 untimed
            if k == 20:
                cpu0 = cpu_times()
            for j in (0, 1) if k % 2 else (1, 0):
                t = time.perf_counter()
                _send(conns[j], payload)
                _recv(conns[j])
                if k >= 20:
                    times[j].append((time.perf_counter() - t) * 1e3)
        cpu1 = cpu_times()
    finally:
        for c in conns:
            c.close()
        server.terminate()
        forwarder.terminate()
    return times[0], times[1], shares(cpu0, cpu1)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--reps", type=int, default=600, help="timed repetitions a row")
    p.add_argument("--quick", action="store_true", help="60 repetitions a row (CI smoke)")
    args = p.parse_args()
    reps = 60 if args.quick else args.reps
    loops = _calibrate(WORK_MS)
    print(
        f"# host jitter, {datetime.date.today()}: {cpu_model()}, {os.cpu_count()} cores, Python "
        f"{platform.python_version()}, load average {os.getloadavg()[0]:.1f} at start; fixed "
        f"work = {loops} loop iterations (about {WORK_MS:.0f} ms), {reps} timed a row"
    )
    print("| row | n | p50 ms | p90 ms | p99 ms | max ms | steal / idle % |")
    print("|---|---|---|---|---|---|---|")
    for gap in (0.0, 5.0):
        c0 = cpu_times()
        ts = fixed_work(reps, loops, gap)
        _row(f"fixed CPU work, {gap:.0f} ms idle before each", ts, shares(c0, cpu_times()))
    for work in (0, loops):
        direct, forwarded, cpu_share = round_trips(reps, work)
        what = f"server works {WORK_MS:.0f} ms" if work else "server answers at once"
        _row(f"TCP round trip, {what}, direct", direct, cpu_share)
        _row(f"TCP round trip, {what}, through a forwarder", forwarded, cpu_share)
        paired = np.asarray(forwarded) - np.asarray(direct)
        _row(f"the forwarder's hop, {what} (paired)", paired, cpu_share)
    return 0


if __name__ == "__main__":
    sys.exit(main())
