"""Test configuration: dtype selection and strict numerics.

``pytest --dtype float64`` (default) enables x64; ``--dtype float32`` runs the suite in single
precision (tests that need float64 skip themselves through the ``x64`` fixture).
"""

import jax
import pytest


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
