"""Test configuration: dtype selection and strict numerics.

``pytest --dtype float64`` (default) enables x64; ``--dtype float32`` runs the suite in single
precision (tests that need float64 skip themselves through the ``x64`` fixture).
"""

import os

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


@pytest.fixture
def x64(request):
    if request.config.getoption("--dtype") != "float64":
        pytest.skip("needs float64")


@pytest.fixture
def dtype(request):
    return request.config.getoption("--dtype")
