"""The Rao-Blackwellised particle filter on compiled kernels (``kernels="numba"``, ``inference/jit/rao_blackwell.py``).

Each statistical test filters ``B`` streams in one run, each stream gives one statistic ``d_b`` (its summed error
against the exact filter: the Kalman bank of ``msp.exact``, or every goal path enumerated where goals switch), and
``|mean d| <= K_SIGMA * sd(d) / sqrt(B)`` (no bias, fixed seed), as ``test_one_engine.py`` does. The clips are
human-like minimum-jerk reaches (``demonstrators.human_reach``), not samples of the model.
"""
from __future__ import annotations

import itertools
import math
import pickle

import linear_oracle
import numpy as np
import pytest
import torch
from test_one_engine import K_SIGMA, bias_sigmas

import motorsim_ppl as msp
from motorsim_ppl import cpd
from motorsim_ppl.inference.fused import FusedEngine
from motorsim_ppl.models import demonstrators, reaching

pytest.importorskip("numba")

STREAMS = 16
PARTICLES = 200


def reaching_clips(streams: int, frames: int = 14, num_targets: int = 3):
    """``(net, z (B, T, 2))``: human-like reaches towards goals 0, 1, 2, ... in turn; frame 4 and one coordinate of
    frame 7 missing in every stream."""
    targets = demonstrators.layout(num_targets)
    z = torch.stack([demonstrators.human_reach(targets, b % num_targets, frames=frames, seed=b).z
                     for b in range(streams)])
    z[:, 4] = math.nan
    z[:, 7, 1] = math.nan
    return reaching.build(targets), z


def compiled(net, **options):
    return msp.compile(net, particles=PARTICLES, seed=0, rao_blackwellize=True, kernels="numba", **options)


def test_the_numba_kernels_run_the_planned_rao_blackwellised_engine():
    net, _ = reaching_clips(1)
    smc = compiled(net)
    assert isinstance(smc.engine, FusedEngine) and smc.engine.kernels == "numba", repr(smc)
    assert smc.method == "rao_blackwell" and not repr(smc).endswith("per-node engine)")


def true_goal_error(result, exact) -> torch.Tensor:
    """Per stream: the summed error of the marginal of the goal its clip reaches for (``b % 3``) ``(B,)``."""
    goals = torch.arange(result.marginal("i").shape[0]) % 3
    pick = goals.view(-1, 1, 1).expand(-1, result.marginal("i").shape[1], 1)
    return (result.marginal("i").gather(2, pick) - exact.marginal("i").gather(2, pick))[..., 0].sum(1)


def test_distinct_streams_agree_with_the_kalman_bank():
    """Every stream its own clip (goals 0, 1, 2 in turn), missing frames included: the goal marginals, the
    log-evidence and the position means against the exact bank of each clip."""
    net, z = reaching_clips(STREAMS)
    result = compiled(net).run({"z": z})
    exact = msp.exact(net).run({"z": z})
    assert bias_sigmas(true_goal_error(result, exact)) < K_SIGMA
    for goal in range(3):
        error = (result.marginal("i")[..., goal] - exact.marginal("i")[..., goal]).sum(1)
        assert bias_sigmas(error) < K_SIGMA, goal
    assert bias_sigmas(result.log_evidence - exact.log_evidence) < K_SIGMA
    assert bias_sigmas((result.mean("x") - exact.mean("x")).sum((1, 2))) < K_SIGMA
    assert torch.isfinite(result.cov("x")).all() and torch.isfinite(result.log_evidence).all()
    tv = 0.5 * (result.marginal("i") - exact.marginal("i")).abs().sum(-1)
    assert float(tv.max()) < 0.05, float(tv.max())   # the RB filter at 200 particles, 3 static goals


def test_streams_missing_different_frames_use_their_own_block_matrices():
    """Each stream its own missing frames and coordinates, so every frame's block matrices differ by stream (the
    kernel reads ``G``, ``H`` and the gains of stream ``b``): still per-stream agreement with the Kalman bank, and
    no larger an error than the torch kernels'. (Every stream reading stream 0's matrices fails the last check by
    4.8 sigma: summed TV 0.62 against 0.003.)"""
    net, z = reaching_clips(STREAMS)
    z[:, 4] = torch.stack([demonstrators.human_reach(demonstrators.layout(3), b % 3, frames=14, seed=b).z[4]
                           for b in range(STREAMS)])
    for b in range(STREAMS):
        z[b, 2 + b % 5] = math.nan
        z[b, 9 + b % 3, b % 2] = math.nan
    smc = compiled(net)
    block, sizes = smc.engine.program.step.block, []
    matrices = block.matrices

    def recorded(*args):
        frame = matrices(*args)
        sizes.append(frame.G.shape[0])
        return frame

    block.matrices = recorded
    result = smc.run({"z": z})
    exact = msp.exact(net).run({"z": z})
    assert STREAMS in sizes   # frames whose matrices differ by stream
    assert bias_sigmas(true_goal_error(result, exact)) < K_SIGMA
    assert bias_sigmas(result.log_evidence - exact.log_evidence) < K_SIGMA
    assert bias_sigmas((result.mean("x") - exact.mean("x")).sum((1, 2))) < K_SIGMA
    # No worse than the torch kernels per stream (one-sided, as test_fused.within_bound): summed TV to exact.
    torch_kernels = msp.compile(net, particles=PARTICLES, seed=0, rao_blackwellize=True).run({"z": z})
    excess = total_variation(result, exact) - total_variation(torch_kernels, exact)
    assert float(excess.mean() / (excess.std() / math.sqrt(STREAMS))) < K_SIGMA, excess


def total_variation(result, exact) -> torch.Tensor:
    """Per stream, the goal marginals' TV to the exact ones summed over frames ``(B,)``."""
    return 0.5 * (result.marginal("i") - exact.marginal("i")).abs().sum(-1).sum(1)


def test_copies_of_one_clip_agree_with_the_kalman_bank_as_the_torch_kernels_do():
    net, z = reaching_clips(1)
    copies = {"z": z.expand(STREAMS, *z.shape[1:])}
    exact = msp.exact(net).run({"z": z[0]})
    for kernels in ("numba", "torch"):
        result = msp.compile(net, particles=PARTICLES, seed=1, rao_blackwellize=True, kernels=kernels).run(copies)
        error = (result.marginal("i")[..., 1] - exact.marginal("i")[:, 1]).sum(1)
        assert bias_sigmas(error) < K_SIGMA, kernels
        assert bias_sigmas(result.log_evidence - float(exact.log_evidence)) < K_SIGMA, kernels


def sticky_net(stay=0.8):
    """A goal that switches (``Sticky``) between two levels x is pulled to; y = x + noise. Discrete draws from the
    flat CDF every frame, the block's offset by the drawn goal."""
    net = msp.DBN("switching levels")
    net.node("i", msp.Discrete(2), init=cpd.Table([0.6, 0.4]), cpd=cpd.Sticky(stay))
    net.node("x", msp.Real(1), init=cpd.LinearGaussian([], np.zeros(1), 0.5),
             cpd=cpd.LinearGaussian([0.6 * np.ones((1, 1))], np.array([[-0.4], [0.4]]), 0.2, given=["x[t-1]", "i"]))
    net.node("y", msp.Real(1), cpd=cpd.Gaussian(0.3, given=["x"]), observed=True)
    return net


def sticky_exact(y: np.ndarray, stay=0.8):
    """``p(i_t | y_0:t)`` ``(T, 2)`` and the log-evidence by every goal path (``2^T`` Kalman filters)."""
    frames = y.shape[0]
    paths = np.array(list(itertools.product(range(2), repeat=frames)))
    count = len(paths)
    F = np.full((count, frames, 1, 1), 0.6)
    b = np.where(paths == 0, -0.4, 0.4)[..., None]
    Q = np.full((count, 1, 1), 0.04)
    increments = linear_oracle.increments(y[None], F, b, Q, np.zeros((count, 1)), np.full((count, 1, 1), 0.25),
                                          np.eye(1), np.full((1, 1), 0.09))[0]          # (T, C)
    transition = stay * np.eye(2) + (1 - stay) * np.array([0.6, 0.4])
    log_prior = np.log(np.array([0.6, 0.4])[paths[:, 0]]) + np.log(transition[paths[:, :-1], paths[:, 1:]]).sum(-1)
    log_joint = np.cumsum(increments, 0) + log_prior
    weights = np.exp(log_joint - log_joint.max(-1, keepdims=True))
    marginal = np.array([[weights[t, paths[:, t] == k].sum() for k in range(2)] for t in range(frames)])
    return marginal / marginal.sum(-1, keepdims=True), float(np.logaddexp.reduce(log_joint[-1]))


def test_switching_goals_drawn_from_the_flat_cdf_agree_with_every_path_enumerated():
    net = sticky_net()
    y = torch.tensor([0.1, 0.5, 0.7, 0.2, -0.3, -0.6, -0.2, 0.4, 0.6, 0.1], dtype=torch.float64).unsqueeze(-1)
    marginal, evidence = sticky_exact(y.numpy())
    smc = compiled(net)
    assert smc.engine.frame_plan.draws.shape[0] == 1   # i is drawn each frame by the compiled kernel
    result = smc.run({"y": y.float().expand(STREAMS, *y.shape)})
    error = (result.marginal("i")[..., 1] - torch.as_tensor(marginal[:, 1])).sum(1)
    assert bias_sigmas(error) < K_SIGMA
    assert bias_sigmas(result.log_evidence - evidence) < K_SIGMA


def test_a_broken_goal_lookup_fails_the_same_check():
    """Power: every particle reading goal 0's offset (strides zeroed) is many standard errors off."""
    net, z = reaching_clips(STREAMS)
    smc = compiled(net)
    plan = smc.engine.frame_plan
    plan.refs[plan.config[0]:, 2] = 0
    result = smc.run({"z": z})
    exact = msp.exact(net).run({"z": z})
    assert bias_sigmas(true_goal_error(result, exact)) > K_SIGMA


@pytest.mark.parametrize("streams", [1, 3])
def test_online_steps_resume_from_pickles_with_the_bits_of_a_run(streams):
    net, z = reaching_clips(streams, frames=8)
    smc = compiled(net, on_collapse="continue")
    observations = z if streams > 1 else z[0]
    whole = smc.run({"z": observations})
    state = smc.init(streams if streams > 1 else None)
    for t in range(z.shape[1]):
        state = pickle.loads(pickle.dumps(smc.step(state, {"z": observations[..., t, :]})))
        assert torch.equal(state.marginal("i"), whole.marginal("i")[..., t, :]), t
    assert torch.equal(state.log_evidence.reshape(-1), whole.log_evidence.reshape(-1))
    again = smc.run({"z": observations})
    assert torch.equal(again.marginal("i"), whole.marginal("i")) and torch.equal(again.mean("x"), whole.mean("x"))


def test_what_the_numba_kernels_do_not_cover_is_an_error_naming_the_fix():
    # (novelty=, preserve= and other resampling schemes run on the torch kernels: tests/test_jit.py, the bits of
    # kernels="torch".)
    observed_goal = msp.DBN("observed goal")
    observed_goal.node("i", msp.Discrete(2), init=cpd.Table([0.5, 0.5]), cpd=cpd.Persist())
    observed_goal.node("x", msp.Real(1), init=cpd.LinearGaussian([], np.zeros(1), 1.0),
                       cpd=cpd.LinearGaussian([np.ones((1, 1))], np.array([[-0.1], [0.1]]), 0.2,
                                              given=["x[t-1]", "i"]))
    observed_goal.node("y", msp.Real(1), cpd=cpd.Gaussian(0.3, given=["x"]), observed=True)
    observed_goal.node("o", msp.Discrete(2), cpd=cpd.Table([[0.9, 0.1], [0.1, 0.9]], given=["i"]), observed=True)
    with pytest.raises(msp.ModelError, match="'o'.*kernels='torch'"):
        compiled(observed_goal)
    modes = msp.DBN("per-mode noise")   # the planned torch kernels carry one covariance per mode; these do not
    modes.node("m", msp.Discrete(2), init=cpd.Table([0.5, 0.5]), cpd=cpd.Persist())
    modes.node("x", msp.Real(1), init=cpd.LinearGaussian([], 0.0, 1.0),
               cpd=cpd.LinearGaussian([0.9], bias=[[0.3], [-0.3]], scale=[0.3, 0.6], given=["x[t-1]", "m"]))
    modes.node("y", msp.Real(1), cpd=cpd.Gaussian(0.5, given=["x"]), observed=True)
    assert msp.compile(modes, rao_blackwellize=True).engine.program.step.block.varies
    with pytest.raises(msp.ModelError, match="per-value noise.*kernels='torch'"):
        compiled(modes)


def test_a_collapsed_stream_raises_naming_its_frame_or_continues_at_minus_infinity():
    """A float64 observation no particle can explain (residual^2 overflows) in stream 1 at frame 3: the torch
    kernels' error and their ``on_collapse="continue"`` answer, the other streams untouched."""
    net, z = reaching_clips(3, frames=8)
    z = z.double()
    z[1, 3] = 1e200
    with pytest.raises(msp.InferenceError, match="frame 3.*stream 1"):
        compiled(net, dtype=torch.float64).run({"z": z})
    results = [msp.compile(net, particles=PARTICLES, seed=0, rao_blackwellize=True, dtype=torch.float64,
                           on_collapse="continue", kernels=kernels).run({"z": z}) for kernels in ("numba", "torch")]
    evidence = [result.log_evidence for result in results]
    assert evidence[0][1] == -math.inf and torch.isfinite(evidence[0][[0, 2]]).all()
    assert torch.equal(*(torch.isinf(result.log_evidence_increments) for result in results))   # frames 3 on, stream 1
    assert not torch.isnan(results[0].marginal("i")).any()
