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


def test_refused_once_the_backend_runs():
    import jax.numpy as jnp

    jnp.zeros(1).block_until_ready()  # this process's backend runs
    assert runtime.backend_started()
    current = runtime.cpu_threads()
    other = 7 if current != 7 else 5
    before = dict(os.environ)
    with pytest.raises(RuntimeError, match="already started"):
        runtime.set_cpu_threads(other)
    assert runtime.set_cpu_threads(other, strict=False) is False
    assert runtime.set_cpu_threads(current) is True  # what it is already: fine
    assert dict(os.environ) == before  # nothing changed


def test_worker_env():
    base = {"PATH": "/bin", runtime.ENV: "3"}
    env = runtime.worker_env(1, base)
    assert env == {"PATH": "/bin", runtime.ENV: "1"} and base[runtime.ENV] == "3"
    assert runtime.worker_env(None, base) == {"PATH": "/bin"}
    assert runtime.worker_env(4)[runtime.ENV] == "4"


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
        env = runtime.worker_env(None)
        res = subprocess.run(
            [sys.executable, "-c", _PROBE, str(n)],
            env=env,
            cwd=helpers.ROOT,
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert res.returncode == 0, res.stderr[-2000:]
        out[n] = json.loads(res.stdout.strip().splitlines()[-1])
        assert out[n]["asked"] == n and out[n]["started"]
    assert out[4]["threads"] - out[1]["threads"] >= 3, out
