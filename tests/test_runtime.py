"""The XLA CPU thread pool setting (runtime.py): checked arguments, refused once the backend runs,
and, in fresh processes, a pool of the asked size (fewer threads for a smaller pool)."""

import json
import os
import subprocess
import sys
import textwrap

import pytest

from eco_jax import runtime

from . import helpers


def test_arguments_are_checked():
    for bad in (0, -2, 1.5, True, "1"):
        with pytest.raises(ValueError, match="threads must be an integer >= 1 or None"):
            runtime.set_cpu_threads(bad)
        with pytest.raises(ValueError, match="threads must be an integer >= 1 or None"):
            runtime.worker_env(bad)


@pytest.mark.parametrize(
    "get, put, values",
    [
        (runtime.cpu_threads, runtime.set_cpu_threads, (7, 5)),
        (runtime.small_loop_bytes, runtime.set_small_loop_bytes, (12345, 54321)),
    ],
    ids=["threads", "small loops"],
)
def test_refused_once_the_backend_runs(get, put, values):
    import jax.numpy as jnp

    jnp.zeros(1).block_until_ready()  # this process's backend runs
    assert runtime.backend_started()
    current = get()
    other = values[0] if current != values[0] else values[1]
    before = dict(os.environ)
    with pytest.raises(RuntimeError, match="already started"):
        put(other)
    assert put(other, strict=False) is False
    assert put(current) is True  # what it is already: fine
    assert dict(os.environ) == before  # nothing changed


def test_worker_env():
    base = {"PATH": "/bin", runtime.ENV: "3"}
    env = runtime.worker_env(1, base)
    assert env == {"PATH": "/bin", runtime.ENV: "1"} and base[runtime.ENV] == "3"
    assert runtime.worker_env(None, base) == {"PATH": "/bin"}
    assert runtime.worker_env(4)[runtime.ENV] == "4"
    flags = {runtime.FLAGS_ENV: "--a=1"}
    env = runtime.worker_env(1, flags, loop_bytes=4096)
    assert runtime.small_loop_bytes(env[runtime.FLAGS_ENV]) == 4096
    assert env[runtime.FLAGS_ENV].startswith("--a=1 ")
    assert runtime.worker_env(1, env, loop_bytes=None)[runtime.FLAGS_ENV] == "--a=1"
    assert runtime.worker_env(1, env)[runtime.FLAGS_ENV] == env[runtime.FLAGS_ENV]  # kept
    only = runtime.worker_env(1, {runtime.FLAGS_ENV: runtime.loop_flags(5)}, loop_bytes=None)
    assert runtime.FLAGS_ENV not in only  # nothing left: the variable goes


def _probe(code: str, *args: str, env: dict, timeout: int = 120):
    """Run `code` in a fresh Python (the repo as cwd) and return its last line, parsed as JSON."""
    res = subprocess.run(
        [sys.executable, "-c", code, *args],
        env=env,
        cwd=helpers.ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    assert res.returncode == 0, res.stderr[-2000:]
    return json.loads(res.stdout.strip().splitlines()[-1])


_PROBE = textwrap.dedent(
    """
    import json, os, sys
    import jax
    from eco_jax import runtime
    assert not runtime.backend_started()
    assert runtime.set_cpu_threads(int(sys.argv[1]))  # after importing jax: still in time
    import jax.numpy as jnp
    jnp.arange(4096.0).reshape(64, 64).dot(jnp.ones(64)).block_until_ready()
    print(json.dumps({"threads": len(os.listdir("/proc/self/task")),
                      "asked": runtime.cpu_threads(), "started": runtime.backend_started()}))
    """
)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="counts threads in /proc")
def test_pool_size_takes_effect_in_a_fresh_process():
    """The asked size reaches XLA: a pool of 4 runs 3 more threads than a pool of 1 (on any
    machine: the size no longer depends on its CPU count). Fails if jaxlib stops reading
    NPROC, which the README's throughput numbers rely on."""
    out = {}
    for n in (1, 4):
        out[n] = _probe(_PROBE, str(n), env=runtime.worker_env(None))
        assert out[n]["asked"] == n and out[n]["started"]
    assert out[4]["threads"] - out[1]["threads"] >= 3, out


# --- small while-loops as one kernel (runtime.set_small_loop_bytes) ---


def test_loop_flags_keep_every_other_flag_and_option():
    flags = "--xla_cpu_use_fusion_emitters=false --xla_backend_extra_options=a=1,b=x"
    got = runtime.loop_flags(4096, flags)
    assert got.split()[0] == "--xla_cpu_use_fusion_emitters=false"
    assert got.split()[1] == (f"--xla_backend_extra_options=a=1,b=x,{runtime.LOOP_OPTION}=4096")
    assert runtime.small_loop_bytes(got) == 4096
    assert runtime.small_loop_bytes(flags) is None and runtime.small_loop_bytes("") is None
    assert runtime.loop_flags(None, got) == flags  # removed again, the rest as it was
    assert runtime.loop_flags(7, runtime.loop_flags(3, "")) == runtime.loop_flags(7, "")
    assert runtime.loop_flags(None, "") == ""
    for bad in (-1, 1.5, True, "4096"):
        with pytest.raises(ValueError, match="nbytes must be an integer >= 0 or None"):
            runtime.set_small_loop_bytes(bad)


_LOOP_PROBE = textwrap.dedent(
    """
    import json, sys
    import numpy as np
    from eco_jax import runtime
    if sys.argv[1] != "unset":
        assert runtime.set_small_loop_bytes(int(sys.argv[1]))
    import jax
    jax.config.update("jax_enable_x64", True)
    import eco_jax as eco
    from tests import helpers
    plans, hist, mask, _ = helpers.real_plans(limit=8, seed=5)
    r = eco.Refiner(plans.shape[1], batch=(), dtype="float64")
    outs = [r(plans[i], hist[i], mask[i]) for i in range(len(plans))]
    print(json.dumps({
        "kernels": r._compiled.as_text().count("xla_cpu_small_call"),
        "plans": [o.plan.tolist() for o in outs],
        "objective": [float(o.objective) for o in outs],
        "status": [int(o.status) for o in outs],
    }))
    """
)


def test_small_loop_kernels_take_effect_and_keep_the_results():
    """With ``SMALL_LOOP_BYTES`` a single-plan refine's three while-loops (the two heading solves
    and the position LM queue) are compiled as kernels (XLA tags them ``xla_cpu_small_call``),
    with XLA's default none are; the refined plans agree to 1e-12 m and rad (headings modulo
    2 pi, as the objective sees them), the same status.
    Fails if jaxlib stops reading the option, which the README's B = 1 numbers rely on."""
    out = {}
    for nbytes in ("unset", str(runtime.SMALL_LOOP_BYTES)):
        env = runtime.worker_env(None, loop_bytes=None)
        out[nbytes] = _probe(_LOOP_PROBE, nbytes, env=env, timeout=300)
    default, kernels = out["unset"], out[str(runtime.SMALL_LOOP_BYTES)]
    assert default["kernels"] == 0 and kernels["kernels"] == 3
    import numpy as np

    got, want = np.asarray(kernels["plans"]), np.asarray(default["plans"])
    np.testing.assert_allclose(got[..., :2], want[..., :2], rtol=0, atol=1e-12)
    turn = np.angle(np.exp(1j * (got[..., 2] - want[..., 2])))  # the objective's wrapped view
    np.testing.assert_allclose(turn, 0.0, rtol=0, atol=1e-12)
    np.testing.assert_allclose(kernels["objective"], default["objective"], rtol=1e-12)
    assert kernels["status"] == default["status"]


def test_the_server_sets_small_loops_and_keeps_a_users_threshold():
    """Only ``eco-jax serve`` (single-plan latency, where the kernels were measured) sets the
    threshold; every other command runs on XLA's default; a threshold in XLA_FLAGS is kept."""
    probe = (
        "import json, sys; from eco_jax import cli, runtime; cli._own_process(sys.argv[1]); "
        "print(json.dumps(runtime.small_loop_bytes()))"
    )
    cases = (
        ("serve", "", runtime.SMALL_LOOP_BYTES),
        ("serve", runtime.loop_flags(0, ""), 0),
        ("study", "", None),
        ("demo", "", None),
    )
    for command, flags, want in cases:
        env = runtime.worker_env(None)
        env[runtime.FLAGS_ENV] = flags
        assert _probe(probe, command, env=env) == want, command
