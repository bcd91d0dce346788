"""Tests run with JAX's x64 mode on, so float64 reference runs are possible; float32 runs are
built explicitly (config sim.dtype) and must stay float32 end to end."""

import jax
import pytest

jax.config.update("jax_enable_x64", True)

from qjax import config  # noqa: E402

PAPER = "configs/paper.toml"


@pytest.fixture(scope="session")
def paper_spec():
    return config.load(PAPER)


def spec_with(*overrides, path=PAPER):
    return config.load(path, list(overrides))
