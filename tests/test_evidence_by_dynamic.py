"""``res.log_evidence_by`` for a discrete latent that changes over time, against brute-force path enumeration.

``log p(o_0:t | h_t = v)``: the conditional evidence of the frame's own value (Bayes' rule on the filtering
marginal); static latents keep their clamped-forward definition (tests/test_kalman_bank_batched.py).
"""
import itertools
import math

import numpy as np
import torch

import motorsim_ppl as msp
from motorsim_ppl import cpd

PRIOR = np.array([0.5, 0.3, 0.2])
TRANSITION = np.array([[0.8, 0.15, 0.05], [0.1, 0.7, 0.2], [0.0, 0.3, 0.7]])
EMISSION = np.array([[0.9, 0.1], [0.5, 0.5], [0.1, 0.9]])


def hmm():
    net = msp.DBN("hmm")
    net.node("h", msp.Discrete(3), init=cpd.Table(PRIOR), cpd=cpd.Table(TRANSITION, given=["h[t-1]"]))
    net.node("o", msp.Discrete(2), cpd=cpd.Table(EMISSION, given=["h"]), observed=True)
    return net


def brute_force(o):
    frames = len(o)
    out = np.zeros((frames, 3))
    for t in range(frames):
        joint, prior = np.zeros(3), np.zeros(3)
        for path in itertools.product(range(3), repeat=t + 1):
            p = PRIOR[path[0]] * np.prod([TRANSITION[a, b] for a, b in zip(path, path[1:])])
            likelihood = np.prod([EMISSION[h, v] for h, v in zip(path, o[: t + 1]) if v >= 0])
            joint[path[-1]] += p * likelihood
            prior[path[-1]] += p
        out[t] = np.log(joint) - np.log(prior)
    return out


def test_evidence_by_a_changing_latent_equals_path_enumeration():
    o = [0, 1, 1, -1, 0]                                  # -1: a missing frame predicts
    result = msp.exact(hmm()).run({"o": torch.tensor(o)})
    got = result.log_evidence_by("h").numpy()
    assert got.shape == (5, 3)
    assert np.abs(got - brute_force(o)).max() < 1e-10
    # Mixing the conditional evidence under the prior marginal gives the evidence itself.
    prior_marginal = np.array([PRIOR @ np.linalg.matrix_power(TRANSITION, t) for t in range(5)])
    total = np.log((np.exp(got) * prior_marginal).sum(-1))
    assert np.abs(total - np.cumsum(result.log_evidence_increments.numpy().reshape(-1))).max() < 1e-10
    assert not math.isnan(float(result.log_evidence))
