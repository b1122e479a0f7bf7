"""A novelty detector at a collapsed frame (``on_collapse="continue"``): the frame counts as missing for it too.

An observation of ``1e200`` is one no particle explains: the stream collapses, its weights and Gaussian block take
the frame as missing (``inference/collapse.py``). ``KLNovelty`` still scored it as observed: on the planned kernels
the score's ``z z^T`` overflowed (``RuntimeWarning``s, then an ``inf - inf`` NaN), on the per-node engine the
belief's Cholesky raised (``LinAlgError``: the filter lost). Now both give that frame no verdict (a NaN score, not
fired), as any missing frame, and run under ``warnings.simplefilter("error")``. Checked on both engines, bootstrap,
optimal and Rao-Blackwellised: the run with the outlier is, but for the stream's ``-inf`` evidence, the run with
that observation missing (scores, fired flags and every other stream's evidence to 1e-12; the collapsed stream's
increments at the other frames too); and on the planned kernels one stream (the score in Python floats) and a
detector with its own ``belief`` (``fused_hooks.frame_of``) take the frame as missing. Without the fix, 15 of 15
cases fail (the planned ones on the RuntimeWarning, the per-node ones on the Cholesky).
"""
from __future__ import annotations

import math
import warnings

import pytest
import torch
from test_learning import TARGETS, reaching_clips

import motorsim_ppl as msp
from motorsim_ppl.inference import KLNovelty
from motorsim_ppl.inference.fused import FusedEngine
from motorsim_ppl.inference.smc import SMCEngine
from motorsim_ppl.models import reaching

METHODS = {"bootstrap": {"proposal": "bootstrap"}, "optimal": {"proposal": "optimal"},
           "rao_blackwell": {"rao_blackwellize": True}}
OUTLIER = (1, 3)   # stream, frame


def filtered(build, method: str, value: float):
    z = reaching_clips(1, frames=12)[0][0].double()
    batch = z.expand(3, *z.shape).clone()
    batch[OUTLIER] = value
    smc = build(reaching.build(TARGETS, stay=0.95), particles=64, seed=0, dtype=torch.float64, novelty=KLNovelty(),
                on_collapse="continue", **METHODS[method])
    assert isinstance(smc.engine, FusedEngine if build is msp.compile else SMCEngine)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        return smc.run({"z": batch})


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("build", [msp.compile, msp.compile_reference], ids=["planned", "per-node"])
def test_a_collapsed_frame_has_no_novelty_verdict_and_the_run_is_that_of_the_frame_missing(build, method):
    result, missing = filtered(build, method, 1e200), filtered(build, method, math.nan)
    stream, frame = OUTLIER
    assert float(result.log_evidence[stream]) == -math.inf
    score, fired = result.extras["novelty_score"], result.extras["novelty_fired"]
    assert math.isnan(float(score[stream, frame])) and not bool(fired[stream, frame])
    torch.testing.assert_close(score, missing.extras["novelty_score"], rtol=0, atol=1e-12, equal_nan=True)
    assert torch.equal(fired, missing.extras["novelty_fired"])
    others = [0, 2]
    torch.testing.assert_close(result.log_evidence[others], missing.log_evidence[others], rtol=0, atol=1e-12)
    kept = [t for t in range(result.log_evidence_increments.shape[1]) if t != frame]
    torch.testing.assert_close(result.log_evidence_increments[stream, kept],
                               missing.log_evidence_increments[stream, kept], rtol=0, atol=1e-12)


class OwnBelief(KLNovelty):
    """A detector with its own ``belief`` (``inference/fused_hooks.py`` runs it on the planned buffers)."""

    def belief(self, *args, **kwargs):
        return super().belief(*args, **kwargs)


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("detector, streams", [(KLNovelty, 1), (OwnBelief, 1), (OwnBelief, 3)])
def test_one_stream_and_a_detector_with_its_own_belief_take_the_collapsed_frame_as_missing(detector, streams, method):
    z = reaching_clips(1, frames=12)[0][0].double()
    batch = z.expand(streams, *z.shape).clone()
    batch[streams // 2, OUTLIER[1]] = 1e200
    smc = msp.compile(reaching.build(TARGETS, stay=0.95), particles=64, seed=0, dtype=torch.float64,
                      novelty=detector(), on_collapse="continue", **METHODS[method])
    assert isinstance(smc.engine, FusedEngine)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        result = smc.run({"z": batch if streams > 1 else batch[0]})
    score = result.extras["novelty_score"].reshape(streams, -1)
    assert math.isnan(float(score[streams // 2, OUTLIER[1]]))
    assert float(result.log_evidence.reshape(-1)[streams // 2]) == -math.inf
    assert bool(torch.isfinite(result.log_evidence.reshape(-1)[[b for b in range(streams) if b != streams // 2]])
                .all())
