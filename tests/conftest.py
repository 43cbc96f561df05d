"""Shared fixtures for the engine tests. Each test keeps torch to one thread: CI has two cores."""

import numpy as np
import pytest
import torch

torch.set_num_threads(1)


@pytest.fixture(scope="session")
def body_model():
    from model.body_model import load_body_model

    return load_body_model()


@pytest.fixture(scope="session")
def template(body_model):
    from model.template import build_template

    return build_template(body_model.v_template.numpy(), body_model.faces)


@pytest.fixture(scope="session")
def engine():
    from model.pipeline import load_engine

    return load_engine(device="cpu")


@pytest.fixture
def rng():
    return np.random.default_rng(7)
