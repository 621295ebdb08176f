"""Test configuration: dtype selection and strict numerics.

``pytest --dtype float64`` (default) enables x64; ``--dtype float32`` runs the suite in single
precision (tests that need float64 skip themselves through the ``x64`` fixture).
"""

import os
import shutil
import tempfile

# scipy's L-BFGS-B calls BLAS on tiny vectors; a multi-threaded OpenBLAS spinning on a loaded
# 2-core machine made each solve 15x slower. The reference is single-core, as in the paper.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("ECO_JAX_CACHE", "0")  # CLI tests: no persistent compile cache in $HOME

import jax  # noqa: E402
import pytest  # noqa: E402


def pytest_addoption(parser):
    parser.addoption("--dtype", default="float64", choices=("float32", "float64"))


def pytest_configure(config):
    jax.config.update("jax_enable_x64", config.getoption("--dtype") == "float64")
    jax.config.update("jax_numpy_rank_promotion", "raise")
    _share_compilation_cache(config)


# One persistent XLA compilation cache per test run, created empty by the first process (the
# xdist controller, or a plain run) and shared with the xdist workers and every subprocess the
# tests start (CLI commands, notebook kernels, the fresh-install venv) through jax's environment
# variables, so that the same program is compiled once per run, not once per process. It is
# removed at the end of the run: every run starts cold, as on a new machine. Eviction on makes
# jax take a file lock around each read and write (two workers may compile the same program).
_CACHE_ENV = "ECO_JAX_TEST_XLA_CACHE"
_CACHE_MAX_BYTES = 4 << 30
_CACHE_MIN_COMPILE_S = 0.5


def _share_compilation_cache(config):
    path = os.environ.get(_CACHE_ENV)
    if path is None:
        path = tempfile.mkdtemp(prefix="eco-jax-test-xla-")
        os.environ[_CACHE_ENV] = path
        config._eco_jax_cache_owner = path
    os.environ["JAX_COMPILATION_CACHE_DIR"] = path
    os.environ["JAX_COMPILATION_CACHE_MAX_SIZE"] = str(_CACHE_MAX_BYTES)
    os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = str(_CACHE_MIN_COMPILE_S)
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_compilation_cache_max_size", _CACHE_MAX_BYTES)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", _CACHE_MIN_COMPILE_S)


def pytest_unconfigure(config):
    path = getattr(config, "_eco_jax_cache_owner", None)
    if path is not None:
        shutil.rmtree(path, ignore_errors=True)


@pytest.fixture
def x64(request):
    if request.config.getoption("--dtype") != "float64":
        pytest.skip("needs float64")


@pytest.fixture
def dtype(request):
    return request.config.getoption("--dtype")
