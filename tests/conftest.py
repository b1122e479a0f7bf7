import os

import matplotlib
import numpy as np
import pytest

matplotlib.use("Agg")
os.environ.setdefault("MPLBACKEND", "Agg")

import torch  # noqa: E402

import motorsim_ppl as msp  # noqa: E402

# Small tensors gain nothing from intra-op threads, and on a busy 2-core machine
# thread contention slows torch by orders of magnitude.
torch.set_num_threads(1)
from motorsim_ppl import cpd  # noqa: E402


@pytest.fixture
def hmm():
    """A 3-state HMM with a binary observation (the contract's toy)."""
    net = msp.DBN("toy")
    net.node("h", msp.Discrete(3), init=cpd.Table(np.full(3, 1 / 3)),
             cpd=cpd.Table(np.full((3, 3), 0.1) + 0.7 * np.eye(3), given=["h[t-1]"]))
    net.node("o", msp.Discrete(2), cpd=cpd.Table(np.array([[0.9, 0.1], [0.5, 0.5], [0.1, 0.9]]), given=["h"]),
             observed=True)
    return net


@pytest.fixture
def fn_chain():
    """A binary chain whose transition is an ``Fn`` CPD: no exact engine can take it."""
    net = msp.DBN("fn")
    net.node("h", msp.Discrete(2), init=cpd.Table([0.5, 0.5]),
             cpd=cpd.Fn(lambda h: torch.distributions.Categorical(probs=torch.full((*h.shape, 2), 0.5)),
                        given=["h[t-1]"]))
    net.node("o", msp.Discrete(2), cpd=cpd.Table([[0.9, 0.1], [0.2, 0.8]], given=["h"]), observed=True)
    return net


@pytest.fixture
def targets():
    from motorsim_ppl.models import demonstrators

    return demonstrators.layout(5)
