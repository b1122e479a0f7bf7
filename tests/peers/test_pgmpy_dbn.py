"""pgmpy's asserted DBN inference values, on the same networks declared as motorsim-ppl DBNs.

Source: pgmpy/pgmpy ``pgmpy/tests/test_inference/test_dbn_inference.py`` (networks from Wang,
Gao & Thompson, "Novel recursive inference algorithm for discrete dynamic Bayesian networks").
pgmpy's ``TabularCPD`` columns are parent values and rows child values; our ``Table`` is
``probs[parent..., child]``, so each table below is pgmpy's transposed. ``forward_inference``
is filtering (``msp.exact(net).run``), ``backward_inference`` smoothing (``.smooth``); the
values are pgmpy's, given to 8 decimals, so they are held to 1e-8.
"""
import numpy as np
import pytest
import torch

import motorsim_ppl as msp
from motorsim_ppl import cpd


def dbn_1():
    net = msp.DBN("pgmpy-dbn-1")
    net.node("Z", msp.Discrete(2), init=cpd.Table([0.8, 0.2]),
             cpd=cpd.Table([[0.9, 0.1], [0.1, 0.9]], given=["Z[t-1]"]))
    net.node("X", msp.Discrete(2), cpd=cpd.Table([[0.9, 0.1], [0.6, 0.4]], given=["Z"]))
    net.node("Y", msp.Discrete(2), cpd=cpd.Table([[0.7, 0.3], [0.2, 0.8]], given=["Z"]), observed=True)
    return net


def dbn_2():
    net = msp.DBN("pgmpy-dbn-2")
    net.node("Z", msp.Discrete(2), init=cpd.Table([0.5, 0.5]),
             cpd=cpd.Table([[0.4, 0.6], [0.7, 0.3]], given=["Z[t-1]"]))
    net.node("X", msp.Discrete(2), cpd=cpd.Table([[0.6, 0.4], [0.9, 0.1]], given=["Z"]))
    net.node("Y", msp.Discrete(2), cpd=cpd.Table([[0.2, 0.8], [0.3, 0.7]], given=["X"]), observed=True)
    return net


@pytest.mark.parametrize("build, evidence, query, frame, expected", [
    (dbn_1, [-1], "X", 0, [0.84, 0.16]),                                   # test_forward_inf_single_variable
    (dbn_1, [0, 0], "Z", 1, [0.95080214, 0.04919786]),                     # ..._with_evidence
    (dbn_1, [0, 0], "X", 1, [0.88524064, 0.11475936]),                     # ..._multiple_variable_with_evidence
    (dbn_2, [1, 0, 1], "X", 2, [0.76738736, 0.23261264]),
])
def test_forward_inference(build, evidence, query, frame, expected):
    marginal = msp.exact(build()).run({"Y": torch.tensor(evidence)}).marginal(query)
    np.testing.assert_allclose(marginal[frame].numpy(), expected, rtol=0, atol=1e-8)


@pytest.mark.parametrize("build, evidence, query, frame, expected", [
    (dbn_2, [0, 1, 1], "X", 0, [0.66594382, 0.33405618]),                  # test_backward_inf_..._with_evidence
    (dbn_1, [0, 0, 0], "Z", 1, [0.98048698, 0.01951302]),
    (dbn_2, [0, 1, 1], "X", 1, [0.7621772, 0.2378228]),                    # ..._multiple_variables_with_evidence
    (dbn_2, [-1], "X", 0, [0.75, 0.25]),                                   # test_backward_inf_multiple_variables
])
def test_backward_inference(build, evidence, query, frame, expected):
    marginal = msp.exact(build()).smooth({"Y": torch.tensor(evidence)}).marginal(query)
    np.testing.assert_allclose(marginal[frame].numpy(), expected, rtol=0, atol=1e-8)
