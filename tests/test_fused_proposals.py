"""User proposals and Pyro guides on the planned kernels (``inference/fused_proposal.py``; issue 13, one engine).

``msp.compile(net, proposal=fn)`` (a callable or a guide with ``init``/``step``) builds a ``FusedEngine``: the
proposal runs on the buffers' batched values, its draws replace the kernels' for the nodes it proposes, and the
weight gains ``log p(x | parents) - log q(x)`` from the planned densities. Checked here as in
``tests/test_one_engine.py``: one run filters ``B`` streams, each stream gives one statistic ``d_b`` (its summed
error against the exact filter), and ``|mean d| <= 4 sd(d) / sqrt(B)`` at a fixed seed. Dropping the ``- log q``
term (the power check of the issue 13 report) fails the exact-answer tests.
"""
from __future__ import annotations

import math
import pickle
import re

import numpy as np
import pyro
import pyro.distributions as dist
import pytest
import torch

import motorsim_ppl as msp
from motorsim_ppl import cpd
from motorsim_ppl.inference.fused import FusedEngine
from motorsim_ppl.inference.smc import SMCEngine
from motorsim_ppl.models import demonstrators, reaching

K_SIGMA = 4.0
STREAMS = 16
A = np.array([[1.0, 0.1], [0.0, 0.95]])
TARGETS = np.array([[0.3, 0.3], [-0.3, 0.3], [0.0, 0.4]])
PROCESS, OBSERVATION = 0.15, 0.3


def tracking_net():
    """x_t = A x_{t-1} + N(0, 0.15^2 I), y_t = x_t + N(0, 0.3^2 I): the Kalman filter is exact."""
    net = msp.DBN("tracking")
    net.node("x", msp.Real(2), init=cpd.LinearGaussian([], np.zeros(2), 1.0),
             cpd=cpd.LinearGaussian([A], np.zeros(2), PROCESS, given=["x[t-1]"]))
    net.node("y", msp.Real(2), cpd=cpd.Gaussian(OBSERVATION, given=["x"]), observed=True)
    return net


def tracking_clip(frames=12, seed=3):
    y = msp.simulate(tracking_net(), frames=frames, seed=seed, dtype=torch.float64)["y"]
    y[4, 1] = math.nan    # one coordinate missing, then a whole frame: the proposal sees ``present``
    y[7] = math.nan
    return {"y": y}


def locally_optimal(prior_mean, prior_scale: float, y, present):
    """``p(x_t | x_{t-1}, y_t)`` per coordinate: ``(mean (B, P, 2), scale (B, 1, 2))``; the prior where ``y`` is
    missing (Doucet et al. 2000, the locally optimal proposal; ``y`` is 0 where missing)."""
    precision = 1.0 / prior_scale ** 2 + present.double() / OBSERVATION ** 2       # (B, 2)
    variance = (1.0 / precision).unsqueeze(1)
    mean = variance * (prior_mean.double() / prior_scale ** 2 + (y.double() / OBSERVATION ** 2).unsqueeze(1))
    return mean, variance.sqrt()


class OptimalProposal:
    """The locally optimal proposal, written by a user as a callable (its weight is ``p(y_t | x_{t-1})``)."""

    num_particles = None   # set by msp.compile

    def __call__(self, t, previous, frame, generator):
        y, present = frame["y"]
        if t == 0:
            prior, scale = torch.zeros(y.shape[0], self.num_particles, 2, dtype=torch.float64), 1.0
        else:
            prior, scale = previous["x"].double() @ torch.as_tensor(A).T, PROCESS
        mean, std = locally_optimal(prior, scale, y, present)
        x = mean + std * torch.randn(mean.shape, generator=generator, dtype=torch.float64)
        log_q = torch.distributions.Normal(mean, std).log_prob(x).sum(-1)
        return {"x": (x.float(), log_q)}


class OptimalPyroGuide:
    """The same proposal as a Pyro guide (the ``SMCFilter`` protocol); ``obs`` is 0 where ``y`` is missing."""

    def init(self, state, obs):
        self.sample(torch.zeros_like(obs["y"]), 1.0, obs["y"])

    def step(self, state, obs):
        self.sample(state["x"] @ torch.as_tensor(A, dtype=state["x"].dtype).T, PROCESS, obs["y"])

    @staticmethod
    def sample(prior, scale, y):
        mean, std = locally_optimal(prior.unsqueeze(1), scale, y, y != 0)
        pyro.sample("x", dist.Normal(mean[:, 0].float(), std[:, 0].float()).to_event(1))


def replicated(observations: dict, streams: int = STREAMS) -> dict:
    return {n: v.expand(streams, *v.shape) for n, v in observations.items()}


def bias_sigmas(per_stream: torch.Tensor) -> float:
    """``|mean d| / (sd(d) / sqrt(B))`` of per-stream statistics ``d`` ``(B,)``."""
    d = per_stream.double()
    return float(d.mean().abs() / (d.std() / math.sqrt(d.numel())))


def two_sample_sigmas(a: torch.Tensor, b: torch.Tensor) -> float:
    """``|mean a - mean b| / sqrt(var a / B_a + var b / B_b)``: Welch's statistic for equal laws' means."""
    a, b = a.double(), b.double()
    return float((a.mean() - b.mean()).abs() / torch.sqrt(a.var() / a.numel() + b.var() / b.numel()))


def assert_planned(smc) -> None:
    assert isinstance(smc.engine, FusedEngine), repr(smc)
    assert "per-node" not in repr(smc) and smc.method == "proposal"


# -- the planned engine is chosen, and agrees with the exact answer ------------------------------------------------
@pytest.mark.parametrize("make", [OptimalProposal, OptimalPyroGuide], ids=["callable", "pyro_guide"])
def test_a_proposal_runs_planned_and_matches_the_kalman_filter(make):
    observations = tracking_clip()
    exact = msp.exact(tracking_net()).run(observations)
    smc = msp.compile(tracking_net(), particles=400, seed=0, proposal=make())
    assert_planned(smc)
    result = smc.run(replicated(observations))
    error = (result.mean("x") - exact.mean("x")).sum((1, 2))               # (B,): summed over frames and dims
    assert bias_sigmas(error) < K_SIGMA, error
    evidence = result.log_evidence - float(exact.log_evidence)
    assert bias_sigmas(evidence) < K_SIGMA, evidence
    # The locally optimal proposal weighs by p(y_t | x_t-1): its evidence is tighter than bootstrap's.
    bootstrap = msp.compile(tracking_net(), particles=400, seed=0, proposal="bootstrap").run(replicated(observations))
    assert float(evidence.std()) < float((bootstrap.log_evidence - float(exact.log_evidence)).std())


def test_batched_streams_of_different_clips_each_match_their_kalman_filter():
    clips = [tracking_clip(seed=s)["y"] for s in range(STREAMS)]
    exact = [msp.exact(tracking_net()).run({"y": y}) for y in clips]
    result = msp.compile(tracking_net(), particles=400, seed=2, proposal=OptimalProposal()).run(
        {"y": torch.stack(clips)})
    error = torch.stack([(result.mean("x")[b] - e.mean("x")).sum() for b, e in enumerate(exact)])
    assert bias_sigmas(error) < K_SIGMA, error
    evidence = result.log_evidence - torch.stack([e.log_evidence for e in exact]).reshape(-1)
    assert bias_sigmas(evidence) < K_SIGMA, evidence


def discrete_proposal(t, previous, frame, generator):
    """h_t uniform over its 3 values: q = 1/3 whatever the data (a poor but valid proposal of a discrete node)."""
    o = frame["o"][0]
    shape = (o.shape[0], previous["h"].shape[1] if previous else 300)
    h = torch.randint(0, 3, shape, generator=generator)
    return {"h": (h, torch.full(shape, -math.log(3.0), dtype=torch.float64))}


def sticky_hmm():
    net = msp.DBN("hmm")
    net.node("h", msp.Discrete(3), init=cpd.Table([0.6, 0.3, 0.1]), cpd=cpd.Sticky(0.8))
    net.node("o", msp.Discrete(2), cpd=cpd.Table([[0.9, 0.1], [0.2, 0.8], [0.5, 0.5]], given=["h"]), observed=True)
    return net


def test_a_proposal_of_a_discrete_node_matches_the_forward_algorithm():
    observations = {"o": torch.tensor([1, 1, 0, -1, 1, 0, 0, 1, 1, 1])}
    exact = msp.exact(sticky_hmm()).run(observations)
    smc = msp.compile(sticky_hmm(), particles=300, seed=1, proposal=discrete_proposal, allocation="prior")
    assert_planned(smc)
    result = smc.run(replicated(observations))
    assert bias_sigmas((result.marginal("h")[..., 0] - exact.marginal("h")[:, 0]).sum(1)) < K_SIGMA
    assert bias_sigmas(result.log_evidence - float(exact.log_evidence)) < K_SIGMA


# -- agreement in law with the per-node reference --------------------------------------------------------------
def control_proposal(t, previous, frame, generator):
    """Reaching: u_t ~ N(0, 1) per coordinate, ignoring the goal (``tests/test_proposals.py``'s poor proposal)."""
    if t == 0:
        return {}
    u = torch.randn(previous["x"].shape, generator=generator)
    return {"u": (u, torch.distributions.Normal(0.0, 1.0).log_prob(u).sum(-1).double())}


def test_reaching_with_a_proposal_agrees_in_law_with_the_per_node_engine():
    """Both engines estimate the same p(goal | z) and evidence: per-stream statistics agree in mean (Welch)."""
    net = reaching.build(TARGETS)
    clip = demonstrators.human_reach(TARGETS, 1, frames=12, seed=4)
    observations = replicated(clip.observations)
    exact = msp.exact(net).run(clip.observations)
    planned = msp.compile(net, particles=300, seed=0, proposal=control_proposal)
    assert_planned(planned)
    generic = msp.compile_reference(net, particles=300, seed=0, proposal=control_proposal)
    assert isinstance(generic.engine, SMCEngine)
    ours, theirs = planned.run(observations), generic.run(observations)
    for result in (ours, theirs):   # each also against the exact bank
        assert bias_sigmas((result.marginal("i")[..., 1] - exact.marginal("i")[:, 1]).sum(1)) < K_SIGMA
    assert two_sample_sigmas(ours.marginal("i")[:, -1, 1], theirs.marginal("i")[:, -1, 1]) < K_SIGMA
    assert two_sample_sigmas(ours.log_evidence, theirs.log_evidence) < K_SIGMA


# -- online: init/step, pickled resume ----------------------------------------------------------------------
@pytest.mark.parametrize("make", [OptimalProposal, OptimalPyroGuide], ids=["callable", "pyro_guide"])
def test_init_step_and_a_pickled_resume_give_the_bits_of_a_run(make):
    observations = tracking_clip()
    smc = msp.compile(tracking_net(), particles=200, seed=5, proposal=make())
    whole = smc.run(observations)
    state = smc.init()
    for t in range(6):
        state = smc.step(state, {"y": observations["y"][t]})
    state = pickle.loads(pickle.dumps(state))
    for t in range(6, observations["y"].shape[0]):
        state = smc.step(state, {"y": observations["y"][t]})
        assert torch.equal(state.mean("x"), whole.mean("x")[t])
    assert torch.equal(state.log_evidence[0], whole.log_evidence)


# -- bad proposals: ModelError naming the node and the frame --------------------------------------------------
def broken(fault):
    def proposal(t, previous, frame, generator):
        proposed = OptimalProposal.__call__(OptimalProposal(), t, previous, frame, generator) if t else {}
        if t == 2:
            x, log_q = proposed["x"]
            proposed["x"] = {"shape": (x[:, :, :1], log_q), "nan": (x.masked_fill(x > 0, math.nan), log_q),
                             "log_q": (x, log_q - math.inf), "name": (x, log_q)}[fault]
            if fault == "name":
                proposed["y"] = proposed.pop("x")
        return proposed

    return proposal


@pytest.mark.parametrize("backend", [None, "generic"])
@pytest.mark.parametrize(("fault", "words"), [("shape", "shape (1, 50, 1); expected"), ("nan", "NaN"),
                                              ("log_q", "not finite"), ("name", "not a latent node")])
def test_a_faulty_proposal_is_a_model_error_naming_the_node_and_frame(fault, words, backend):
    build = msp.compile_reference if backend == "generic" else msp.compile
    smc = build(tracking_net(), particles=50, seed=0, proposal=broken(fault))
    node = "'y'" if fault == "name" else "'x'"
    words = re.escape(words)
    with pytest.raises(msp.ModelError, match=f"node {node} at frame 2.*{words}|{words}.*node {node} at frame 2"):
        smc.run(tracking_clip())


def test_proposing_an_allocated_node_at_frame_0_names_the_fix():
    def goal_proposal(t, previous, frame, generator):
        shape = (frame["z"][0].shape[0], 60)
        return {"i": (torch.zeros(shape, dtype=torch.long), torch.zeros(shape, dtype=torch.float64))}

    net = reaching.build(TARGETS)
    clip = demonstrators.human_reach(TARGETS, 1, frames=4, seed=1)
    with pytest.raises(msp.ModelError, match="allocation='prior'"):
        msp.compile(net, particles=60, proposal=goal_proposal).run(clip.observations)


def test_proposing_a_persistent_node_reads_it_at_t_minus_1():
    """Proposing i_t = i_{t-1} with log q = 0 is the bootstrap draw of a Persist node: the same law (and, past
    frame 0, the weight log p - log q = 0), so the posterior still matches the exact bank."""
    def keep_goal(t, previous, frame, generator):
        if t == 0:
            return {}
        goal = previous["i"].clone()
        return {"i": (goal, torch.zeros(goal.shape, dtype=torch.float64))}

    net = reaching.build(TARGETS)
    clip = demonstrators.human_reach(TARGETS, 1, frames=10, seed=4)
    exact = msp.exact(net).run(clip.observations)
    smc = msp.compile(net, particles=300, seed=0, proposal=keep_goal)
    assert_planned(smc)
    result = smc.run(replicated(clip.observations))
    assert bias_sigmas((result.marginal("i")[..., 1] - exact.marginal("i")[:, 1]).sum(1)) < K_SIGMA
    assert bias_sigmas(result.log_evidence - float(exact.log_evidence)) < K_SIGMA


# -- densities the kernels plan otherwise: an ``Fn`` node, full-covariance noise ------------------------------
def test_a_proposed_fn_node_is_weighed_by_its_own_log_prob():
    """x declared as an ``Fn`` (no planned form): the same model as ``tracking_net``, so the same Kalman answer."""
    net = msp.DBN("tracking-fn")
    net.node("x", msp.Real(2), init=cpd.LinearGaussian([], np.zeros(2), 1.0),
             cpd=cpd.Fn(lambda x: torch.distributions.Independent(torch.distributions.Normal(
                 x @ torch.as_tensor(A, dtype=x.dtype).T, PROCESS), 1), given=["x[t-1]"]))
    net.node("y", msp.Real(2), cpd=cpd.Gaussian(OBSERVATION, given=["x"]), observed=True)
    observations = tracking_clip()
    exact = msp.exact(tracking_net()).run(observations)
    smc = msp.compile(net, particles=400, seed=3, proposal=OptimalProposal())
    assert_planned(smc)
    result = smc.run(replicated(observations))
    assert bias_sigmas((result.mean("x") - exact.mean("x")).sum((1, 2))) < K_SIGMA
    assert bias_sigmas(result.log_evidence - float(exact.log_evidence)) < K_SIGMA


def test_a_full_covariance_node_drawn_from_its_prior_by_the_proposal_keeps_the_exact_evidence():
    """u_t drawn by the proposal from its own CPD, N(gain (target_i - x_{t-1}), Q): ``log p - log q`` must vanish,
    so the planned full-covariance density (``fused_noise``, with its constant) is checked against the evidence."""
    from test_noise_forms import GAIN, INVERSE_COV, reaching_with_covariances
    from test_noise_forms import TARGETS as COV_TARGETS

    def inverse_model(t, previous, frame, generator):
        if t == 0:
            return {}
        x, goal = previous["x"].double(), previous["i"]
        mean = GAIN * (torch.as_tensor(COV_TARGETS)[goal] - x)
        factor = torch.linalg.cholesky(torch.as_tensor(INVERSE_COV))
        u = mean + torch.randn(mean.shape, generator=generator, dtype=torch.float64) @ factor.T
        log_q = torch.distributions.MultivariateNormal(mean, scale_tril=factor).log_prob(u)
        return {"u": (u, log_q)}

    z = demonstrators.human_reach(COV_TARGETS, goal=1, frames=10, seed=0).z.double()
    exact = msp.exact(reaching_with_covariances()).run({"z": z})
    smc = msp.compile(reaching_with_covariances(), particles=1000, seed=0, proposal=inverse_model,
                      dtype=torch.float64)
    assert_planned(smc)
    result = smc.run(replicated({"z": z}))
    assert bias_sigmas(result.log_evidence - float(exact.log_evidence)) < K_SIGMA, result.log_evidence
    assert bias_sigmas((result.marginal("i")[..., 1] - exact.marginal("i")[:, 1]).sum(1)) < K_SIGMA


# -- with SQMC resampling, and with a novelty detector ---------------------------------------------------------
def test_a_proposal_with_sqmc_resampling_runs_planned_and_matches_the_kalman_filter():
    """``qmc=True``: Hilbert-ordered resampling from the Sobol set (the kernels' own draws from it too); the
    proposal's draws stay its own. Still the Kalman answer, and init/step (pickled) gives the run's bits."""
    observations = tracking_clip()
    exact = msp.exact(tracking_net()).run(observations)
    smc = msp.compile(tracking_net(), particles=400, seed=0, proposal=OptimalProposal(), qmc=True)
    assert_planned(smc)
    assert smc.engine.qmc
    result = smc.run(replicated(observations))
    assert bias_sigmas((result.mean("x") - exact.mean("x")).sum((1, 2))) < K_SIGMA
    assert bias_sigmas(result.log_evidence - float(exact.log_evidence)) < K_SIGMA
    whole, state = smc.run(observations), smc.init()
    for t in range(observations["y"].shape[0]):
        state = pickle.loads(pickle.dumps(smc.step(state, {"y": observations["y"][t]})))
    assert torch.equal(state.log_evidence[0], whole.log_evidence)


class TowardTheObservation:
    """Reaching: ``u_t ~ N((z_t - x_{t-1}) / dt, 0.4^2)`` (``docs/guides/proposal.md``), around 0 where z is missing."""

    def __call__(self, t, previous, frame, generator):
        if t == 0:
            return {}
        z, present = frame["z"]
        x = previous["x"]
        mean = torch.where(present.all(-1).reshape(-1, 1, 1), (z.unsqueeze(1).to(x.dtype) - x) / 0.04,
                           torch.zeros_like(x))
        u = mean + 0.4 * torch.randn(x.shape, generator=generator, dtype=x.dtype)
        return {"u": (u, torch.distributions.Normal(mean, 0.4).log_prob(u).sum(-1).double())}


def per_stream(result, clips) -> dict:
    """``(B,)`` statistics: log-evidence, mean p(final goal) over the last 10 frames, injections."""
    final = torch.tensor([c.final_goal for c in clips])
    last = result.marginal("i")[:, -10:].gather(2, final.view(-1, 1, 1).expand(-1, 10, 1))[..., 0].mean(1)
    return {"log_evidence": result.log_evidence.double(), "final_goal": last.double(),
            "injections": result.diagnostics.injected.double().sum(-1)}


FORCED = dict(threshold=-math.inf, fraction=0.3, refractory=4, mass=0.05)   # injects at frames 1, 6, 11, ...


def engines_with_novelty(detector, count=48, frames=45):
    """Per-stream statistics of the planned and the per-node engine, same user proposal and detector, same feints."""
    targets, clips = demonstrators.clip_set(3, count, True, seed=31, frames=frames)
    z = torch.stack([c.z for c in clips])
    net = reaching.build(targets)
    planned = msp.compile(net, particles=200, seed=0, proposal=TowardTheObservation(), novelty=detector)
    assert_planned(planned)
    reference = msp.compile_reference(net, particles=200, seed=1, proposal=TowardTheObservation(), novelty=detector)
    assert isinstance(reference.engine, SMCEngine)
    return per_stream(planned.run({"z": z}), clips), per_stream(reference.run({"z": z}), clips)


@pytest.mark.stat
@pytest.mark.filterwarnings("ignore::motorsim_ppl.errors.DegeneracyWarning")
def test_a_proposal_with_novelty_runs_planned_and_injects_as_the_per_node_engine():
    """A user proposal with a detector forced to inject every 5th frame (the injected component given mass 0.05,
    so the injection law weighs in every statistic) on 48 three-target feints: per stream, the planned engine's
    log-evidence and final-goal probability agree with the per-node engine's (paired differences within 4
    standard errors of their spread over the streams); both inject on the same schedule."""
    from motorsim_ppl.inference import novelty

    ours, theirs = engines_with_novelty(novelty.KLNovelty(**FORCED))
    assert torch.equal(ours["injections"], theirs["injections"]) and float(ours["injections"].mean()) == 9
    for name in ("log_evidence", "final_goal"):
        difference = ours[name] - theirs[name]
        assert bias_sigmas(difference) < K_SIGMA, (name, float(difference.mean()), float(difference.std()))
    assert float(ours["final_goal"].mean()) > 0.7   # rejuvenated after the feint's switch
