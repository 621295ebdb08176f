"""Per-call overhead of the AlpaSim egodriver proxy (``eco-jax serve alpasim``) on ``drive``.

Run ``python bench/serve_latency.py`` (300 calls a path; ``--quick``: 60, a CI smoke). Four
processes, as deployed plus a baseline: a driver (a carla-driver-interface ``BaseDriver`` in
alpasim mode whose plan is an arc plus AR(1) noise, 0.1 s poses to 3 s, ``--samples`` sampled
alternatives); the proxies (one refining, one ``--dry-run``, in one process, compiled before
serving with ``serve.alpasim.warm_up``); a bare forwarder; and this client, the runtime: one
session per path, an ego driving the same arc at 10 Hz with its egomotion submitted before every
``drive``, the four paths' drive calls interleaved step by step (rotating order) so load drifts
hit all of them alike.

Columns: wall time of one ``drive`` call seen by the runtime (p50, p99, max) for the driver
directly; through the bare forwarder, the lean baseline (a dozen lines of grpcio that relay
every unary call's bytes and deadline, no metadata, in a process of its own that imports
neither jax nor eco_jax: what any Python gRPC hop costs on this machine); through the dry-run
proxy (the same hop in eco_jax's proxy process) and through the refining proxy (the hop plus
ECO on every trajectory). The overhead rows are the paired per-step differences to the direct
call, with how many calls' overhead exceeds the goal ("over 5 ms"): the max and that count show
rare stalls that a p99 of a few hundred calls hides. The driver's own ``drive`` method varies
from call to call (Python building 31 poses: 2.9 ms p50 and 5 ms p99 on the Intel Xeon kind,
about 5 and 8-10 ms on the AMD EPYC kind), and a paired difference of two calls carries that
variation twice; the "less the driver's time" rows subtract the time the driver itself spent in
``drive`` on each call (measured inside the driver process), so they read the hop's own cost,
and "ECO proxy - bare forwarder" reads ECO's. The goal is judged on the plain paired rows. A
line after the table also gives each path's p99 less the direct p99 (two distributions'
quantiles, which is what "p99 through the proxy against direct" can also mean; it is not an
overhead any one call had, and it can be negative).

The header gives the host's steal time over the timed calls (``/proc/stat``: the share of CPU
time the hypervisor gave to other guests while this VM wanted it). On a shared 2-core VM the
host stretches a fixed 5 ms of CPU work to 7-15 ms at the p99 after an idle gap
(``bench/host_jitter.py``; bench/RESULTS.md, "The floor of a hop on this kind"), which a paired
p99 of two calls, each with the driver's work in it, reads as overhead; the bare forwarder's row
shows how much of the goal that leaves.
"""

import argparse
import datetime
import multiprocessing as mp
import os
import platform
import queue
import sys
import time

import numpy as np
from _host import cpu_model, cpu_times, shares

GOAL_P99_MS = 5.0  # issue 17: p99 overhead per drive call on 2 cores
STEP_US = 100_000  # 10 Hz egomotion and drive calls


def _arc(t: np.ndarray) -> np.ndarray:
    """(x, y, yaw) of the ego's route at times t (s): 8 m/s on a 0.05 rad/s arc."""
    v, w = 8.0, 0.05
    return np.stack([v / w * np.sin(w * t), v / w * (1 - np.cos(w * t)), w * t], -1)


def _driver_process(samples: int, ports, stop, drive_ms) -> None:
    from carla_driver_interface.driver import BaseDriver, DriveResult
    from carla_driver_interface.geometry import Pose, Trajectory
    from carla_driver_interface.server import serving

    class ArcNoise(BaseDriver):
        name = "arc_noise"

        def _plan(self, pose, rng, now_us):
            t = 0.1 * np.arange(1, 31)
            e = np.zeros((30, 2))
            for i, w in enumerate(rng.standard_normal((30, 2))):
                e[i] = (0.7 * e[i - 1] if i else 0.0) + 0.71 * w
            local = _arc(now_us * 1e-6 + t)
            local[:, :2] += 0.3 * e * (t / 3.0)[:, None]
            plan, inv = Trajectory.empty(), pose.inverse()
            for i in range(30):
                p = Pose.from_xyz_yaw(local[i, 0], local[i, 1], 0.0, local[i, 2])
                plan.append(now_us + (i + 1) * STEP_US, inv @ p)
            return plan

        def drive(self, ctx):
            t0 = time.perf_counter()
            result = self._drive(ctx)
            ms = (time.perf_counter() - t0) * 1e3
            drive_ms.put((ctx.session.uuid, ctx.time_now_us, ms))
            return result

        def _drive(self, ctx):
            s = ctx.session
            pose = s.latest_pose() or Pose.identity()
            rng = np.random.default_rng([s.seed, s.drive_count])
            plans = [self._plan(pose, rng, ctx.time_now_us) for _ in range(1 + samples)]
            return DriveResult(trajectory_in_rig=plans[0], sampled_trajectories_in_rig=plans[1:])

    with serving(ArcNoise(), port=0, host="127.0.0.1", mode="alpasim") as port:
        ports.put(port)
        stop.wait()


def _bare_process(upstream: int, ports, stop) -> None:
    """The lean baseline: relay every unary call's bytes to `upstream`, nothing else; jax-free."""
    from concurrent import futures

    import grpc
    from carla_driver_interface.protocol import channel_options

    channel = grpc.insecure_channel(f"127.0.0.1:{upstream}", options=channel_options())

    class Forward(grpc.GenericRpcHandler):
        def service(self, details):
            call = channel.unary_unary(details.method)  # no (de)serializer: bytes both ways
            return grpc.unary_unary_rpc_method_handler(
                lambda request, context: call(request, timeout=context.time_remaining())
            )

    server = grpc.server(
        futures.ThreadPoolExecutor(max_workers=8), handlers=[Forward()], options=channel_options()
    )
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    ports.put(port)
    stop.wait()
    channel.close()
    server.stop(0)


def _proxy_process(upstream: int, ports, stop) -> None:
    from eco_jax import cli

    # as the eco-jax program does: small loops as kernels, unless XLA_FLAGS sets a threshold
    # (...small_while_loop_byte_threshold=0 for XLA's default)
    cli._own_process("serve")
    import jax

    jax.config.update("jax_enable_x64", True)  # as the CLI does
    from eco_jax.serve.alpasim import ProxyConfig, serving, warm_up

    config = ProxyConfig()
    warm = warm_up(config, horizons_s=(3.0,))
    with (
        serving(f"127.0.0.1:{upstream}", config=config) as (_, eco_port),
        serving(f"127.0.0.1:{upstream}", config=ProxyConfig(dry_run=True)) as (_, dry_port),
    ):
        ports.put((eco_port, dry_port, warm))
        stop.wait()


def _run(calls: int, samples: int):
    import grpc
    from carla_driver_interface.geometry import Pose
    from carla_driver_interface.protocol import EgodriverServiceStub, channel_options, egodriver_pb2

    ctx = mp.get_context("spawn")  # no fork of grpc or jax state
    stop, ports, drive_ms = ctx.Event(), ctx.Queue(), ctx.Queue()
    driver = ctx.Process(target=_driver_process, args=(samples, ports, stop, drive_ms), daemon=True)
    driver.start()
    driver_port = ports.get(timeout=120)
    proxies = ctx.Process(target=_proxy_process, args=(driver_port, ports, stop), daemon=True)
    proxies.start()
    eco_port, dry_port, warm = ports.get(timeout=600)
    bare = ctx.Process(target=_bare_process, args=(driver_port, ports, stop), daemon=True)
    bare.start()
    bare_port = ports.get(timeout=120)
    paths = {
        "direct": driver_port,
        "bare forwarder": bare_port,
        "dry-run proxy": dry_port,
        "ECO proxy": eco_port,
    }
    stubs = {
        name: EgodriverServiceStub(
            grpc.insecure_channel(f"127.0.0.1:{port}", options=channel_options())
        )
        for name, port in paths.items()
    }
    times = {name: [] for name in paths}
    refined = 0
    try:
        for name, stub in stubs.items():
            stub.start_session(
                egodriver_pb2.DriveSessionRequest(session_uuid=name, random_seed=1), timeout=30
            )
        warmup = 20  # untimed: the history fills, the last shapes compile
        for k in range(warmup + calls):
            if k == warmup:
                cpu0 = cpu_times()
            now = k * STEP_US
            q = _arc(np.array([now * 1e-6]))[0]
            pose = Pose.from_xyz_yaw(q[0], q[1], 0.0, q[2]).to_proto_at_time(now)
            order = list(stubs)[k % len(stubs) :] + list(stubs)[: k % len(stubs)]
            answers = {}
            for name in order:
                ego = egodriver_pb2.RolloutEgoTrajectory(session_uuid=name)
                ego.trajectory.poses.append(pose)
                stubs[name].submit_egomotion_observation(ego, timeout=30)
                request = egodriver_pb2.DriveRequest(session_uuid=name, time_now_us=now)
                t0 = time.perf_counter()
                answers[name] = stubs[name].drive(request, timeout=60)
                if k >= warmup:
                    times[name].append((time.perf_counter() - t0) * 1e3)
            a, b = answers["direct"].trajectory, answers["ECO proxy"].trajectory
            refined += k >= warmup and a != b
            assert answers["dry-run proxy"].trajectory == a
            assert answers["bare forwarder"].trajectory == a
        cpu1 = cpu_times()
    finally:
        stop.set()
        proxies.join(10)
        bare.join(10)
        driver.join(10)
    own = {}
    while True:  # the driver's drive() times, by (session, time)
        try:
            uuid, now, ms = drive_ms.get(timeout=2)
        except queue.Empty:
            break
        own[uuid, now] = ms
    steps = [k * STEP_US for k in range(warmup, warmup + calls)]
    drv = {name: np.array([own.get((name, t), np.nan) for t in steps]) for name in paths}
    steal = shares(cpu0, cpu1)[0]  # NaN for a run shorter than the counters can resolve
    return {name: np.array(ts) for name, ts in times.items()}, drv, warm, refined, steal


def _row(label: str, ms: np.ndarray, overhead: bool = True) -> None:
    """A table row: calls, p50, p99, the largest, and (an overhead row) how many exceed the goal;
    NaN values (calls the driver's times did not match) are left out.

    The last two columns show what a p99 of a few hundred calls cannot: a stall that hits about
    one call in a hundred (as protobuf's malloc_trim did, bench/RESULTS.md) sets the largest
    value whether or not it moves the p99."""
    ms = ms[np.isfinite(ms)]
    over = int((ms > GOAL_P99_MS).sum()) if overhead else "-"
    print(
        f"| {label} | {len(ms)} | {np.percentile(ms, 50):.2f} | {np.percentile(ms, 99):.2f} | "
        f"{ms.max():.2f} | {over} |"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="60 calls a path (CI smoke)")
    parser.add_argument("--calls", type=int, default=300, help="timed drive calls a path")
    parser.add_argument("--samples", type=int, default=0, help="sampled trajectories a drive")
    args = parser.parse_args()
    calls = 60 if args.quick else args.calls
    load0 = os.getloadavg()[0]
    times, drv, warm, refined, steal = _run(calls, args.samples)
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    import grpc
    import jax

    print(
        f"# eco_jax AlpaSim proxy overhead per drive call, {datetime.date.today()}: {cpu_model()}, "
        f"{cores} cores, Python {platform.python_version()}, jax {jax.__version__}, grpcio "
        f"{grpc.__version__}, load average {load0:.1f} -> {os.getloadavg()[0]:.1f}"
    )
    print(
        f"# {calls} timed calls a path after 20 untimed; 1 + {args.samples} trajectories of 31 "
        f"poses (0.1 s to 3 s) a drive; ECO refined {refined} of {calls} plans; proxy warm-up "
        f"{warm:.1f} s; host steal time {steal:.1f} % of CPU time over the timed calls"
    )
    print(f"| path | calls | p50 ms | p99 ms | max ms | over {GOAL_P99_MS:.0f} ms |")
    print("|---|---|---|---|---|---|")
    for name, ts in times.items():
        _row(name, ts, overhead=False)
    hops = ("bare forwarder", "dry-run proxy", "ECO proxy")
    for name in hops:
        _row(f"overhead, {name} - direct (paired)", times[name] - times["direct"])
    for name in hops:
        d = (times[name] - drv[name]) - (times["direct"] - drv["direct"])
        _row(f"overhead less the driver's drive() time, {name}", d)
    d = (times["ECO proxy"] - drv["ECO proxy"]) - (times["bare forwarder"] - drv["bare forwarder"])
    _row("ECO proxy - bare forwarder, less the driver's time (ECO's own cost)", d)
    own = np.concatenate(list(drv.values()))
    print(
        f"# the driver's own drive(): p50 {np.nanpercentile(own, 50):.2f} ms, p99 "
        f"{np.nanpercentile(own, 99):.2f} ms"
    )
    p99 = np.percentile(times["ECO proxy"] - times["direct"], 99)
    floor = np.percentile(times["bare forwarder"] - times["direct"], 99)
    tails = {
        name: np.percentile(times[name], 99) - np.percentile(times["direct"], 99) for name in hops
    }
    print(
        "# the p99 through each path less the direct p99 (quantiles of the two distributions, "
        "not of the paired difference): "
        + ", ".join(f"{name} {d:+.2f} ms" for name, d in tails.items())
    )
    verdict = "met" if p99 <= GOAL_P99_MS else "NOT met"
    print(
        f"# goal p99 overhead <= {GOAL_P99_MS:.0f} ms on 2 cores: {verdict} ({p99:.2f} ms; "
        f"the bare forwarder alone {floor:.2f} ms)"
    )
    sys.stdout.flush()


if __name__ == "__main__":
    main()
