"""Human-like recordings for the tests of ``models.demos``: minimum-jerk reaches (``demonstrators``, not the
model) of unequal lengths (30-39 frames), alternating between the targets."""
import numpy as np

from motorsim_ppl.models import demonstrators


def human_like_recordings(count: int, seed: int = 0, targets: int = 2):
    """``(layout (targets, 2), recordings [(T_k, 2) arrays], labels)``; recording ``k`` reaches ``k % targets``."""
    layout = demonstrators.layout(targets)
    rng = np.random.default_rng(seed)
    clips = [demonstrators.human_reach(layout, k % targets, frames=int(rng.integers(30, 40)), seed=rng)
             for k in range(count)]
    return layout, [c.z.numpy() for c in clips], [k % targets for k in range(count)]
