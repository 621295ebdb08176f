"""Per-call overhead of ECO on ``drive``: the AlpaSim egodriver proxy (``eco-jax serve alpasim``)
and ECO inside the driver's process (``eco_jax.serve.driver.EcoDriver``).

Run ``python bench/serve_latency.py`` (300 calls a path; ``--quick``: 60, a CI smoke). Five
processes, as deployed plus a baseline: a driver (a carla-driver-interface ``BaseDriver`` in
alpasim mode whose plan is an arc plus AR(1) noise, 0.1 s poses to 3 s, ``--samples`` sampled
alternatives); the proxies (one refining, one ``--dry-run``, in one process, compiled before
serving with ``serve.alpasim.warm_up``); the same driver wrapped in an ``EcoDriver``, served by
carla-driver-interface in a process of its own (compiled before serving the same way, read from
the proxies' compilation cache of this run, with the same XLA settings); a bare forwarder; and
this client, the runtime: one session per path, an ego driving the same arc at 10 Hz with its
egomotion submitted before every ``drive``, the five paths' drive calls interleaved step by step
(rotating order) so load drifts hit all of them alike.

Columns: wall time of one ``drive`` call seen by the runtime (p50, p99, max) for the driver
directly; through the bare forwarder, the lean baseline (a dozen lines of grpcio that relay
every unary call's bytes and deadline, no metadata, in a process of its own that imports
neither jax nor eco_jax: what any Python gRPC hop costs on this machine); through the dry-run
proxy (the same hop in eco_jax's proxy process), through the refining proxy (the hop plus
ECO on every trajectory), and to the EcoDriver (no hop: ECO in the driver's own ``drive``). The
overhead rows are the paired per-step differences to the direct call, with how many calls'
overhead exceeds the goal ("over 5 ms"): the max and that count show rare stalls that a p99 of
a few hundred calls hides. The driver's own ``drive`` method varies from call to call (Python
building 31 poses: 2.9 ms p50 and 5 ms p99 on the Intel Xeon kind, about 5 and 8-10 ms on the
AMD EPYC kind), and a paired difference of two calls carries that variation twice; the "less
the driver's time" rows subtract the time the driver itself (for the EcoDriver: the inner
driver) spent in ``drive`` on each call (measured inside the driver process), so they read the
hop's own cost, and "ECO proxy - bare forwarder" reads ECO's. The EcoDriver's process also
times its whole ``drive`` beside the inner driver's: their difference is ECO's cost per call
inside the driver, without the noise of pairing calls to two processes. The goals are judged on
the plain paired rows. A line after the table also gives each path's p99 less the direct p99 (two
distributions' quantiles, which is what "p99 through the proxy against direct" can also mean;
it is not an overhead any one call had, and it can be negative).

ECO inside the driver has two targets: its p50 overhead at most ECO's own refine time plus
0.3 ms, and its p99 overhead below the proxy's by at least the bare hop's p99. ECO's own refine
time is ``eco.refine`` of one plan (B = 1, N = 6, K = 2), timed in the EcoDriver's process
before it serves: back to back, and with ``REFINE_GAP_S`` of idle time before each call, as the
process idles between its drive calls here (a cold core makes the same solve several times
slower, bench/RESULTS.md); the p50 target is judged against both. The same process times
``AlpasimAdapter.refine`` of one drive's plan after the same idle: the step EcoDriver runs.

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
import shutil
import sys
import tempfile
import time
from typing import NamedTuple

import numpy as np
from _host import cpu_model, cpu_times, shares

GOAL_P99_MS = 5.0  # issue 17: p99 overhead per drive call on 2 cores
IN_DRIVER_P50_SLACK_MS = 0.3  # ms: EcoDriver's p50 overhead target, eco.refine's p50 + this
REFINE_GAP_S = 0.04  # idle time before each gapped eco.refine call: the EcoDriver's, here
STEP_US = 100_000  # 10 Hz egomotion and drive calls
IN_DRIVER = "ECO in the driver"  # the EcoDriver path's name (and its session's uuid)
WHOLE = "EcoDriver.drive"  # the key of the EcoDriver's whole drive() times


def _arc(t: np.ndarray) -> np.ndarray:
    """(x, y, yaw) of the ego's route at times t (s): 8 m/s on a 0.05 rad/s arc."""
    v, w = 8.0, 0.05
    return np.stack([v / w * np.sin(w * t), v / w * (1 - np.cos(w * t)), w * t], -1)


def _arc_noise(samples: int, drive_ms):
    """The bench's driver: plans the arc plus AR(1) noise; puts (session, time, ms) of each of
    its ``drive`` calls on `drive_ms`."""
    from carla_driver_interface.driver import BaseDriver, DriveResult
    from carla_driver_interface.geometry import Pose, Trajectory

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

    return ArcNoise()


def _driver_process(samples: int, ports, stop, drive_ms) -> None:
    from carla_driver_interface.server import serving

    with serving(_arc_noise(samples, drive_ms), port=0, host="127.0.0.1", mode="alpasim") as port:
        ports.put(port)
        stop.wait()


def _refine_times(calls: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ms of ``eco.refine`` of one plan (B = 1, N = 6, K = 2, the defaults), compiled first:
    `calls` back to back, then `calls` each after ``REFINE_GAP_S`` idle; and, after the same
    idle, of ``AlpasimAdapter.refine`` of one drive's plan (the step EcoDriver runs per plan).
    Plans vary by call."""
    import jax

    import eco_jax as eco
    from eco_jax.adapters.alpasim import AlpasimAdapter, Trajectory

    rng = np.random.default_rng(0)
    t = 0.5 * np.arange(1, 7)
    plans = [
        np.stack([8 * t + 0.3 * rng.standard_normal(6), 0.3 * rng.standard_normal(6), 0 * t], -1)
        for _ in range(16)
    ]
    history, mask = np.array([[-8.0, 0.0, 0.0], [-4.0, 0.0, 0.0]]), np.ones(2, bool)
    adapter, now = AlpasimAdapter(), 59 * STEP_US  # 6 s of the arc, as the adapter keeps
    for j in range(60):
        x, y, yaw = _arc(np.array([j * 0.1]))[0]
        adapter.submit_egomotion(j * STEP_US, (x, y, 0.0), (np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)))
    rel = np.arange(31) * STEP_US
    arc = _arc((now + rel) * 1e-6)
    drives = [
        Trajectory(
            now + rel,
            np.stack([arc[:, 0], arc[:, 1] + 0.1 * rng.standard_normal(31), 0 * rel], -1),
            np.stack([np.cos(arc[:, 2] / 2), 0 * rel, 0 * rel, np.sin(arc[:, 2] / 2)], -1),
        )
        for _ in range(16)
    ]

    def once(i: int) -> float:
        t0 = time.perf_counter()
        jax.block_until_ready(eco.refine(plans[i % len(plans)], history, mask).plan)
        return (time.perf_counter() - t0) * 1e3

    def step(i: int) -> float:
        t0 = time.perf_counter()
        adapter.refine(drives[i % len(drives)], now)  # numpy out: blocks
        return (time.perf_counter() - t0) * 1e3

    for i in range(5):  # compiled, and warm
        once(i)
        step(i)
    tight = [once(i) for i in range(calls)]
    gapped, steps = [], []
    for i in range(calls):
        time.sleep(REFINE_GAP_S)
        gapped.append(once(i))
        time.sleep(REFINE_GAP_S)
        steps.append(step(i))
    return np.array(tight), np.array(gapped), np.array(steps)


def _eco_driver_process(samples: int, ports, stop, drive_ms, refine_calls: int) -> None:
    """The driver wrapped in an ``EcoDriver``, served as ``carla-driver-interface serve`` serves
    it, with the XLA settings docs/simulators.md gives for latency (``eco-jax serve``'s)."""
    from eco_jax import runtime

    if runtime.small_loop_bytes() is None:
        runtime.set_small_loop_bytes(runtime.SMALL_LOOP_BYTES, strict=False)
    from carla_driver_interface.server import serving

    from eco_jax.serve.alpasim import ProxyConfig, warm_up
    from eco_jax.serve.driver import EcoDriver

    class Timed(EcoDriver):  # its whole drive() timed too, beside the inner's
        def drive(self, ctx):
            t0 = time.perf_counter()
            result = super().drive(ctx)
            drive_ms.put((WHOLE, ctx.time_now_us, (time.perf_counter() - t0) * 1e3))
            return result

    config = ProxyConfig()
    refine_ms = _refine_times(refine_calls)
    warm = warm_up(config, horizons_s=(3.0,))
    driver = Timed(_arc_noise(samples, drive_ms), config)
    with serving(driver, port=0, host="127.0.0.1", mode="alpasim") as port:
        ports.put((port, warm, refine_ms))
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


class Run(NamedTuple):
    """What one run measured (ms arrays are per timed step, paired across paths)."""

    times: dict  # path -> (calls,) ms of each drive call seen by the runtime
    drv: dict  # path -> (calls,) ms the driver itself spent in drive() (NaN: not matched)
    warm: float  # s: the proxies' warm-up
    warm_in_driver: float  # s: the EcoDriver process's warm-up
    refined: int  # plans the ECO proxy changed
    refined_in_driver: int  # plans the EcoDriver changed
    refine_ms: tuple  # ms arrays: eco.refine of one plan back to back, gapped; the adapter's step
    steal: float  # % of CPU time stolen by the host over the timed calls


def _start(ctx, samples: int, calls: int, stop, ports, drive_ms):
    """Start the five server processes; returns them, the ports by path, and the EcoDriver
    process's (warm-up s, refine ms). The EcoDriver process starts after the proxies' warm-up
    has filled this run's compilation cache, so that it reads the programs instead of compiling
    them a second time on the same cores."""
    driver = ctx.Process(target=_driver_process, args=(samples, ports, stop, drive_ms), daemon=True)
    driver.start()
    driver_port = ports.get(timeout=120)
    proxies = ctx.Process(target=_proxy_process, args=(driver_port, ports, stop), daemon=True)
    proxies.start()
    eco_port, dry_port, warm = ports.get(timeout=600)
    in_driver = ctx.Process(
        target=_eco_driver_process, args=(samples, ports, stop, drive_ms, calls), daemon=True
    )
    in_driver.start()
    in_driver_port, warm_in_driver, refine_ms = ports.get(timeout=600)
    bare = ctx.Process(target=_bare_process, args=(driver_port, ports, stop), daemon=True)
    bare.start()
    bare_port = ports.get(timeout=120)
    paths = {
        "direct": driver_port,
        "bare forwarder": bare_port,
        "dry-run proxy": dry_port,
        "ECO proxy": eco_port,
        IN_DRIVER: in_driver_port,
    }
    return (driver, proxies, in_driver, bare), paths, (warm, warm_in_driver, refine_ms)


def _loop(paths: dict, calls: int, warmup: int):
    """The runtime: every path's session driven step by step; returns the ms of each timed
    call by path, the plans each ECO path changed, and the CPU counters over the timed calls."""
    import grpc
    from carla_driver_interface.geometry import Pose
    from carla_driver_interface.protocol import EgodriverServiceStub, channel_options, egodriver_pb2

    stubs = {
        name: EgodriverServiceStub(
            grpc.insecure_channel(f"127.0.0.1:{port}", options=channel_options())
        )
        for name, port in paths.items()
    }
    times = {name: [] for name in paths}
    refined = {"ECO proxy": 0, IN_DRIVER: 0}
    for name, stub in stubs.items():
        stub.start_session(
            egodriver_pb2.DriveSessionRequest(session_uuid=name, random_seed=1), timeout=30
        )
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
        a = answers["direct"].trajectory
        for name in refined:
            refined[name] += k >= warmup and answers[name].trajectory != a
        assert answers["dry-run proxy"].trajectory == a
        assert answers["bare forwarder"].trajectory == a
        assert answers[IN_DRIVER].trajectory.poses[-1] == a.poses[-1]  # the endpoint, exact
    return times, refined, (cpu0, cpu_times())


def _run(calls: int, samples: int) -> Run:
    ctx = mp.get_context("spawn")  # no fork of grpc or jax state
    stop, ports, drive_ms = ctx.Event(), ctx.Queue(), ctx.Queue()
    cache = tempfile.mkdtemp(prefix="eco-jax-serve-latency-")  # this run's, removed after it
    saved = {k: os.environ.get(k) for k in _CACHE_ENV}
    os.environ.update({k: cache if v is None else v for k, v in _CACHE_ENV.items()})
    processes = ()
    warmup = 20  # untimed: the history fills, the last shapes compile
    try:
        processes, paths, (warm, warm_in_driver, refine_ms) = _start(
            ctx, samples, calls, stop, ports, drive_ms
        )
        times, refined, (cpu0, cpu1) = _loop(paths, calls, warmup)
    finally:
        stop.set()
        for p in processes:
            p.join(10)
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        shutil.rmtree(cache, ignore_errors=True)
    own = {}
    while True:  # the drivers' drive() times, by (session, time)
        try:
            uuid, now, ms = drive_ms.get(timeout=2)
        except queue.Empty:
            break
        own[uuid, now] = ms
    steps = [k * STEP_US for k in range(warmup, warmup + calls)]
    drv = {name: np.array([own.get((name, t), np.nan) for t in steps]) for name in paths}
    drv[WHOLE] = np.array([own.get((WHOLE, t), np.nan) for t in steps])
    steal = shares(cpu0, cpu1)[0]  # NaN for a run shorter than the counters can resolve
    return Run(
        {name: np.array(ts) for name, ts in times.items()}, drv, warm, warm_in_driver,
        refined["ECO proxy"], refined[IN_DRIVER], refine_ms, steal,
    )  # fmt: skip


# jax's persistent compilation cache for the run's two jax processes (the value None: the run's
# own directory); every program is written, so the second process compiles none of the first's
_CACHE_ENV = {
    "JAX_COMPILATION_CACHE_DIR": None,
    "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
    "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0",
}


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


def _verdict(ok: bool) -> str:
    return "met" if ok else "NOT met"


def _print_table(run: Run) -> None:
    times, drv = run.times, run.drv
    print(f"| path | calls | p50 ms | p99 ms | max ms | over {GOAL_P99_MS:.0f} ms |")
    print("|---|---|---|---|---|---|")
    for name, ts in times.items():
        _row(name, ts, overhead=False)
    hops = ("bare forwarder", "dry-run proxy", "ECO proxy", IN_DRIVER)
    for name in hops:
        _row(f"overhead, {name} - direct (paired)", times[name] - times["direct"])
    for name in hops:
        d = (times[name] - drv[name]) - (times["direct"] - drv["direct"])
        _row(f"overhead less the driver's drive() time, {name}", d)
    d = (times["ECO proxy"] - drv["ECO proxy"]) - (times["bare forwarder"] - drv["bare forwarder"])
    _row("ECO proxy - bare forwarder, less the driver's time (ECO's own cost)", d)
    _row(
        "EcoDriver's drive() less its inner drive(), in its process (ECO's own cost)",
        drv[WHOLE] - drv[IN_DRIVER],
    )
    own = np.concatenate([drv[name] for name in times])
    print(
        f"# the driver's own drive(): p50 {np.nanpercentile(own, 50):.2f} ms, p99 "
        f"{np.nanpercentile(own, 99):.2f} ms"
    )
    tails = {
        name: np.percentile(times[name], 99) - np.percentile(times["direct"], 99) for name in hops
    }
    print(
        "# the p99 through each path less the direct p99 (quantiles of the two distributions, "
        "not of the paired difference): "
        + ", ".join(f"{name} {d:+.2f} ms" for name, d in tails.items())
    )


def _print_goals(run: Run) -> None:
    """The proxy's goal (issue 17) and ECO-in-the-driver's two targets."""
    times = run.times
    p = {
        name: np.percentile(times[name] - times["direct"], (50, 99))
        for name in ("bare forwarder", "ECO proxy", IN_DRIVER)
    }
    print(
        f"# goal p99 overhead <= {GOAL_P99_MS:.0f} ms on 2 cores: "
        f"{_verdict(p['ECO proxy'][1] <= GOAL_P99_MS)} ({p['ECO proxy'][1]:.2f} ms; "
        f"the bare forwarder alone {p['bare forwarder'][1]:.2f} ms)"
    )
    tight, gapped, step = (np.percentile(ms, (50, 99)) for ms in run.refine_ms)
    print(
        f"# eco.refine, one plan (B = 1, N = 6, K = 2), in the EcoDriver's process: p50 "
        f"{tight[0]:.2f} ms, p99 {tight[1]:.2f} ms back to back; p50 {gapped[0]:.2f} ms, p99 "
        f"{gapped[1]:.2f} ms after {REFINE_GAP_S * 1e3:.0f} ms idle; AlpasimAdapter.refine of "
        f"one drive's plan (EcoDriver's step) after the same idle: p50 {step[0]:.2f} ms, p99 "
        f"{step[1]:.2f} ms ({len(run.refine_ms[0])} calls each)"
    )
    p50 = p[IN_DRIVER][0]
    inside = np.nanpercentile(run.drv[WHOLE] - run.drv[IN_DRIVER], 50)
    print(
        f"# target: EcoDriver p50 overhead <= eco.refine p50 + {IN_DRIVER_P50_SLACK_MS} ms: "
        f"{_verdict(p50 <= gapped[0] + IN_DRIVER_P50_SLACK_MS)} against the gapped refine, "
        f"{_verdict(p50 <= tight[0] + IN_DRIVER_P50_SLACK_MS)} against back to back "
        f"({p50:.2f} ms paired over the wire, {inside:.2f} ms inside its process; bounds "
        f"{gapped[0] + IN_DRIVER_P50_SLACK_MS:.2f} ms, {tight[0] + IN_DRIVER_P50_SLACK_MS:.2f} ms)"
    )
    bound = p["ECO proxy"][1] - p["bare forwarder"][1]
    print(
        f"# target: EcoDriver p99 overhead <= ECO proxy p99 - bare forwarder p99: "
        f"{_verdict(p[IN_DRIVER][1] <= bound)} ({p[IN_DRIVER][1]:.2f} ms; "
        f"{p['ECO proxy'][1]:.2f} - {p['bare forwarder'][1]:.2f} = {bound:.2f} ms)"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="60 calls a path (CI smoke)")
    parser.add_argument("--calls", type=int, default=300, help="timed drive calls a path")
    parser.add_argument("--samples", type=int, default=0, help="sampled trajectories a drive")
    args = parser.parse_args()
    calls = 60 if args.quick else args.calls
    load0 = os.getloadavg()[0]
    run = _run(calls, args.samples)
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    import grpc
    import jax

    print(
        f"# eco_jax ECO overhead per drive call (AlpaSim proxy, EcoDriver), "
        f"{datetime.date.today()}: {cpu_model()}, {cores} cores, Python "
        f"{platform.python_version()}, jax {jax.__version__}, grpcio {grpc.__version__}, load "
        f"average {load0:.1f} -> {os.getloadavg()[0]:.1f}"
    )
    print(
        f"# {calls} timed calls a path after 20 untimed; 1 + {args.samples} trajectories of 31 "
        f"poses (0.1 s to 3 s) a drive; ECO refined {run.refined} (proxy) and "
        f"{run.refined_in_driver} (EcoDriver) of {calls} plans; warm-up {run.warm:.1f} s "
        f"(proxies), {run.warm_in_driver:.1f} s (EcoDriver, from the proxies' cache); host "
        f"steal time {run.steal:.1f} % of CPU time over the timed calls"
    )
    _print_table(run)
    _print_goals(run)
    sys.stdout.flush()


if __name__ == "__main__":
    main()
