"""What ``msp.compile`` runs: the exact bank by default where it is exact and no dearer; ``method``; ``device=``."""
import importlib

import numpy as np
import pytest
import torch

import motorsim_ppl as msp
from motorsim_ppl import cpd
from motorsim_ppl.inference.fused import FusedEngine
from motorsim_ppl.inference.smc import SMCEngine
from motorsim_ppl.models import demonstrators, reaching


def goals(count: int, seed: int = 0) -> np.ndarray:
    return demonstrators.layout(count, jitter=0.002, seed=seed)


def test_150_static_goals_run_the_exact_bank_with_500_particles():
    targets = goals(150)
    net = reaching.build(targets)
    smc = msp.compile(net, particles=500)
    assert smc.method == "exact_bank" and "exact Kalman bank over 150" in repr(smc)
    z = demonstrators.human_reach(targets, 37, seed=3).z      # a human-like reach, not drawn from the model
    result, exact = smc.run({"z": z}), msp.exact(net).run({"z": z})
    tv = 0.5 * (result.marginal("i") - exact.marginal("i")).abs().sum(-1)
    assert float(tv.max()) <= 1e-6
    assert result.marginal("i").shape == (z.shape[0], 150) and result.method == "exact_bank"
    state = smc.init()                                         # online too, same answer
    for t in range(z.shape[0]):
        state = smc.step(state, {"z": z[t]})
    assert float((state.marginal("i") - exact.marginal("i")[-1]).abs().max()) <= 1e-9


def test_more_goals_than_particles_runs_a_filter_and_says_which():
    net = reaching.build(goals(1000))
    smc = msp.compile(net, particles=500)
    assert smc.method == "rao_blackwell" and "rao_blackwell" in repr(smc) and "particles=500" in repr(smc)
    z = demonstrators.human_reach(goals(1000), 10, frames=6, seed=1).z
    assert smc.run({"z": z}).marginal("i").shape == (6, 1000)


def test_the_bank_is_left_for_the_filter_when_asked():
    net = reaching.build(goals(5))
    assert msp.compile(net, rao_blackwellize=True).method == "rao_blackwell"
    assert msp.compile(net, novelty=msp.inference.KLNovelty()).method == "rao_blackwell"
    assert msp.compile(net, proposal="bootstrap").method == "bootstrap"
    assert msp.compile(net, particles=4).method == "rao_blackwell"       # 5 configurations > 4 particles
    switching = reaching.build(goals(5), stay=0.95)
    assert msp.compile(switching).method == "rao_blackwell"              # the goal changes: no exact bank


def test_method_names_what_runs():
    net = msp.DBN("chain")
    net.node("h", msp.Discrete(2), init=cpd.Table([0.5, 0.5]),
             cpd=cpd.Table([[0.9, 0.1], [0.2, 0.8]], given=["h[t-1]"]))
    net.node("o", msp.Discrete(2), cpd=cpd.Table([[0.8, 0.2], [0.3, 0.7]], given=["h"]), observed=True)
    assert msp.compile(net, proposal="optimal").method == "bootstrap"   # nothing real to propose
    reach = reaching.build(goals(3))

    def proposal(t, previous, frame, generator):
        return {}

    assert msp.compile(reach, proposal=proposal).method == "proposal"
    assert msp.compile(reach, proposal="optimal").method == "optimal"


def test_device_argument():
    net = reaching.build(goals(3))
    assert msp.compile(net, device="cpu", proposal="bootstrap").device == "cpu"
    with pytest.raises(msp.ModelError, match="not a torch device"):
        msp.compile(net, device="banana")
    with pytest.raises(msp.ModelError, match="only 'cpu' and 'cuda'"):
        msp.compile(net, device="meta")
    if not torch.cuda.is_available():
        with pytest.raises(msp.ModelError, match="no CUDA device"):
            msp.compile(net, device="cuda")


def test_params_being_fitted_are_refused_off_the_cpu_by_name(monkeypatch):
    """The gradient replay builds CPU tensors: on a GPU it would fail inside torch, so the compile stage refuses it,
    naming the node and device='cpu' (decided by ``gradient_device_refusal``, checked here without a GPU)."""
    from motorsim_ppl.compiler.compile import gradient_device_refusal
    from motorsim_ppl.learning import Objective, demonstrations

    fitted = reaching.build(goals(3), gain=msp.Param(1.0), sigma_i=msp.Param(0.3, positive=True))
    z = demonstrators.human_reach(goals(3), 1, frames=5, seed=0).z
    objective = Objective(fitted, demonstrations(fitted, {"z": z}), "smc")
    theta = {n: t.clone().requires_grad_() for n, t in objective.initial().items()}
    attached = objective.network(theta)
    refusal = gradient_device_refusal(attached, "cuda:0")
    assert "device='cuda:0'" in refusal and "require gradients" in refusal and "device='cpu'" in refusal
    assert gradient_device_refusal(attached, "cpu") is None
    assert gradient_device_refusal(reaching.build(goals(3)), "cuda:0") is None   # nothing fitted: the kernels run there
    # compile() asks it before planning anything on the device (a CUDA device faked: without the guard the planned
    # kernels are built on it, a RuntimeError here).
    compile_module = importlib.import_module("motorsim_ppl.compiler.compile")   # (the package exports the function)
    monkeypatch.setattr(compile_module, "resolve_device", lambda device: "cuda:0")
    for proposal in ("bootstrap", "optimal", None):
        with pytest.raises(msp.ModelError, match="node 'u' has parameters that require gradients.*device='cpu'"):
            msp.compile(attached, particles=20, proposal=proposal, device="cuda")


def test_backend_is_a_compatibility_alias():
    net = reaching.build(goals(3))
    assert msp.compile(net, backend="fused").method == msp.compile(net).method == "exact_bank"
    with pytest.raises(msp.ModelError, match="backend"):
        msp.compile(net, backend="turbo")


def test_the_reference_engine_has_its_own_name():
    """``backend="generic"`` is deprecated for ``msp.compile_reference``: the per-node engine, never the bank."""
    net = reaching.build(goals(3))
    reference = msp.compile_reference(net, particles=50)
    assert isinstance(reference.engine, SMCEngine) and reference.method == "rao_blackwell"
    assert isinstance(msp.compile(net, particles=50, rao_blackwellize=True).engine, FusedEngine)
    assert not isinstance(msp.compile(net, particles=50).engine, SMCEngine)   # the context is reset
    with pytest.deprecated_call(match="compile_reference"):
        deprecated = msp.compile(net, particles=50, backend="generic")
    assert isinstance(deprecated.engine, SMCEngine) and deprecated.method == reference.method
    for option in ("backend", "kernels"):
        with pytest.raises(msp.ModelError, match=option):
            msp.compile_reference(net, **{option: "fused" if option == "backend" else "torch"})
    with pytest.raises(msp.ModelError, match="torch kernels only"):   # not silently the per-node torch engine
        msp.compile(net, backend="generic", kernels="numba")
    assert msp.compile_reference(net, 40, 3).num_particles == 40   # particles, seed: positional as in compile
