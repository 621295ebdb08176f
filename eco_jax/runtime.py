"""The XLA CPU runtime's thread pool: how many threads run ECO's compiled programs.

jax's CPU client sizes the pool its programs run on once, when the backend starts (the first
array operation of the process): from the CPUs the process may use, or from the environment
variable ``NPROC`` when it is set (abseil's ``AvailableCPUs``, which XLA reads for that size).
ECO's programs are long chains of small operations (18 unknowns per plan, a while-loop over
lanes of a few hundred plans); on a 2-core CPU a pool of two hands them between its threads
and loses more than the second core gives:

    2-core Intel Xeon, N = 6, float64, B = 4096 real-log plans (``bench/cpu_threads.py``):
    XLA's pool of 2: 8.6-11 us per plan, 1.5 CPU-seconds a second; a pool of 1: 6.6-7.0 us
    per plan, 1.0; two one-thread workers side by side: 3.6 us per plan for the machine.
    The results are the same numbers: the pool does not change the arithmetic.

So a job that refines many plans uses one thread per process and one process per core
(``stream.run(..., workers=W)``, ``eco-jax refine --workers W``), and a user process that does
little else than ECO may ask for one thread before it starts jax's backend:

    from eco_jax import runtime
    runtime.set_cpu_threads(1)       # before the first jax computation of the process

The setting is the process's: every jax CPU program of the process runs on that pool,
including a policy's, so the library never sets it on its own (the ``eco-jax refine`` command
does, for its own process and its workers).
"""

import os

ENV = "NPROC"  # the variable XLA's CPU client reads for its thread-pool size


def backend_started() -> bool:
    """True once jax's backends have started in this process (the pool size is then fixed)."""
    from jax._src import xla_bridge

    return xla_bridge.backends_are_initialized()


def cpu_threads() -> int | None:
    """The pool size this process asks for (``NPROC``), or None for XLA's own choice."""
    value = os.environ.get(ENV)
    if value is None or not value.strip().isdigit() or int(value) < 1:
        return None
    return int(value)


def check_threads(threads) -> int | None:
    """Validate a pool size: None (XLA's choice) or an integer >= 1; raise ValueError else."""
    if threads is None:
        return None
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
        raise ValueError(f"threads must be an integer >= 1 or None, got {threads!r}")
    return threads


def set_cpu_threads(threads: int | None, *, strict: bool = True) -> bool:
    """Ask XLA for a CPU pool of `threads` threads (None: XLA's own choice, the CPU count).

    Args:
        threads: pool size >= 1, or None.
        strict: raise when the backend has already started with another setting; with False,
            return False instead and change nothing.

    Returns:
        True when the pool will have the asked size (set now, or already so).

    Raises:
        ValueError: `threads` is not None or an integer >= 1.
        RuntimeError: (strict) jax's backend has already started, so its pool is fixed; set
            ``NPROC`` in the environment before Python starts instead.
    """
    threads = check_threads(threads)
    if cpu_threads() == threads:
        return True
    if backend_started():
        if strict:
            raise RuntimeError(
                f"set_cpu_threads({threads}): jax's CPU backend has already started in this "
                f"process, with {ENV}={os.environ.get(ENV)!r}; call it before the first jax "
                f"computation, or start Python with {ENV}={threads} in the environment"
            )
        return False
    if threads is None:
        os.environ.pop(ENV, None)
    else:
        os.environ[ENV] = str(threads)
    return True


def worker_env(threads: int | None = 1, base: dict | None = None) -> dict:
    """The environment for a worker process whose jax pool has `threads` threads.

    Args:
        threads: pool size >= 1, or None (XLA's choice: ``NPROC`` removed).
        base: the environment to start from (default ``os.environ``).
    """
    threads = check_threads(threads)
    env = dict(os.environ if base is None else base)
    env.pop(ENV, None)
    if threads is not None:
        env[ENV] = str(threads)
    return env
