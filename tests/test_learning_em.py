"""msp.fit(engine="em"): Baum-Welch counts, monotone evidence, agreement with gradient fitting, recovery."""
import numpy as np
import pytest
import torch
from test_learning import P0, A, E, hmm

import motorsim_ppl as msp
from motorsim_ppl import cpd
from motorsim_ppl.learning import Objective, demonstrations
from motorsim_ppl.learning.em import expected_counts


def _start(seed=1):
    rng = np.random.default_rng(seed)
    return hmm(np.full(3, 1 / 3), 0.5 * A + 0.5 * rng.dirichlet(np.full(3, 5.0), 3),
               0.5 * E + 0.5 * rng.dirichlet(np.full(3, 5.0), 3), wrap=msp.Param)


def _alpha_beta_counts(p0, transition, emission, o):
    """Transition and emission counts from an explicit scaled alpha-beta recursion (numpy), one sequence."""
    frames = len(o)
    alpha, beta, scale = np.zeros((frames, 3)), np.ones((frames, 3)), np.zeros(frames)
    alpha[0] = p0 * emission[:, o[0]]
    for t in range(frames):
        if t:
            alpha[t] = alpha[t - 1] @ transition * emission[:, o[t]]
        scale[t] = alpha[t].sum()
        alpha[t] /= scale[t]
    for t in range(frames - 2, -1, -1):
        beta[t] = transition @ (emission[:, o[t + 1]] * beta[t + 1]) / scale[t + 1]
    pairs = sum(alpha[t - 1][:, None] * transition * (emission[:, o[t]] * beta[t])[None] / scale[t]
                for t in range(1, frames))
    gamma = alpha * beta
    emitted = np.stack([gamma[o == k].sum(0) for k in range(3)], -1)
    return pairs, emitted, gamma[0], np.log(scale).sum()


def test_expected_counts_are_the_forward_backward_marginals():
    observed = msp.simulate(hmm(P0, A, E), 25, streams=3, seed=4)["o"]
    start = _start()
    objective = Objective(start, demonstrations(start, {"o": observed}))
    evidence, counts = expected_counts(objective, objective.initial())
    values = {n: p.value.numpy() for n, p in objective.params.items()}
    pairs, emitted, first, total = (sum(parts) for parts in zip(*[
        _alpha_beta_counts(values["h.init.probs"], values["h.probs"], values["o.probs"], o.numpy())
        for o in observed]))
    assert evidence == pytest.approx(total, abs=1e-9)
    for name, expected in (("h.probs", pairs), ("o.probs", emitted), ("h.init.probs", first)):
        assert np.allclose(counts[name].numpy(), expected, atol=1e-9), name


def test_em_evidence_never_decreases_and_recovers_tables_from_200_sequences():
    observed = msp.simulate(hmm(P0, A, E), 40, streams=200, seed=0)
    fit = msp.fit(_start(), {"o": observed["o"]}, steps=200, engine="em", tolerance=1e-6)
    steps = torch.diff(fit.history)
    # Monotone up to float round-off of a sum over 8000 frames.
    assert float(steps.min()) >= -1e-9 * float(fit.history.abs().max()), float(steps.min())
    assert fit.engine == "em" and fit.stopped == "plateau" and fit.best_step == len(fit.history) - 1
    errors = [float((fit.params[n] - torch.as_tensor(t)).abs().mean()) for n, t in (("h.probs", A), ("o.probs", E))]
    assert max(errors) <= 0.05, errors
    truth = float(msp.exact(hmm(P0, A, E)).run({"o": observed["o"]}).log_evidence.sum())
    assert fit.log_evidence >= truth


def _slope(net, observed):
    """Largest |dL/dtheta| of the exact evidence at ``net``'s Params (0 at a stationary point)."""
    objective = Objective(net, demonstrations(net, {"o": observed}))
    leaves = {n: t.clone().requires_grad_() for n, t in objective.initial().items()}
    objective(leaves).backward()
    return max(float(t.grad[torch.isfinite(t.grad)].abs().max()) for t in leaves.values())


def test_em_converges_to_a_stationary_point_of_the_exact_evidence():
    observed = msp.simulate(hmm(P0, A, E), 20, streams=30, seed=2)["o"]
    em = msp.fit(_start(3), {"o": observed}, steps=400, engine="em", tolerance=1e-9)
    start, end = _slope(_start(3), observed), _slope(em.net, observed)
    assert em.stopped == "plateau" and end < 1e-3 * start, (start, end)


@pytest.mark.slow
def test_em_and_gradient_fitting_agree_on_the_optimum():
    observed = msp.simulate(hmm(P0, A, E), 20, streams=30, seed=2)["o"]
    em = msp.fit(_start(3), {"o": observed}, steps=400, engine="em", tolerance=1e-8)
    gradient = msp.fit(_start(3), {"o": observed}, steps=400, lr=0.1, tolerance=1e-7, patience=50)
    assert gradient.stopped == "plateau" and abs(em.log_evidence - gradient.log_evidence) < 1e-3
    for name in em.params:
        assert float((em.params[name] - gradient.params[name]).abs().max()) < 0.01, name


def test_em_honours_labels_and_keeps_the_clamped_prior():
    net = msp.DBN("labelled")
    net.node("i", msp.Discrete(2), init=cpd.Table(msp.Param([0.5, 0.5])))
    net.node("o", msp.Discrete(3), cpd=cpd.Table(msp.Param(np.full((2, 3), 1 / 3)), given=["i"]), observed=True)
    truth = np.array([[0.7, 0.2, 0.1], [0.1, 0.1, 0.8]])
    rng = np.random.default_rng(0)
    labels = rng.integers(0, 2, 300)
    o = torch.tensor(np.stack([rng.choice(3, 20, p=truth[y]) for y in labels]))
    fit = msp.fit(net, {"o": o}, labels={"i": labels}, engine="em", steps=5)
    counts = np.stack([[np.mean(o[labels == y].numpy() == k) for k in range(3)] for y in range(2)])
    # Supervised: one M-step is the per-label frequency table, and i's prior has nothing to learn from.
    assert np.allclose(fit.params["o.probs"].numpy(), counts, atol=1e-12)
    assert torch.equal(fit.params["i.init.probs"], torch.tensor([0.5, 0.5], dtype=torch.float64))


@pytest.mark.parametrize("make, words", [
    (lambda: _sticky(), "'h.stay' is the 'stay' argument of a Sticky CPD; EM updates Table probabilities"),
])
def test_em_on_a_model_it_cannot_update_names_the_fix(make, words):
    net = make()
    data = {"o": torch.zeros(2, 5, dtype=torch.long)}   # real-valued networks: test_learning_em_gaussian.py
    with pytest.raises(msp.ModelError, match=words):
        msp.fit(net, data, engine="em", steps=2)


def _sticky():
    net = msp.DBN("sticky")
    net.node("h", msp.Discrete(2), init=cpd.Table([0.5, 0.5]), cpd=cpd.Sticky(msp.Param(0.9, lower=0, upper=1)))
    net.node("o", msp.Discrete(2), cpd=cpd.Table(msp.Param([[0.8, 0.2], [0.2, 0.8]]), given=["h"]), observed=True)
    return net


def test_unknown_engine_names_the_choices():
    with pytest.raises(msp.ModelError, match="engine='bfgs'; use None .*'em'.*'svi'"):
        msp.fit(_start(), {"o": torch.zeros(2, 5, dtype=torch.long)}, engine="bfgs")
