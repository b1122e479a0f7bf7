"""``motorsim demo --intentions``' figure: one colour per intention and per target across every panel, one legend."""
from __future__ import annotations

import numpy as np
from matplotlib.colors import to_rgba

from motorsim_ppl.experiments import intentions_demo
from motorsim_ppl.models import demonstrators


def figure_of_every_intention():
    names = list(intentions_demo.SEQUENCES)
    targets = demonstrators.layout(intentions_demo.NUM_TARGETS)
    clips = [intentions_demo.make_clip(targets, intentions_demo.SEQUENCES, j, seed=(0, j)) for j in range(len(names))]
    rng = np.random.default_rng(0)
    posteriors = []
    for clip in clips:
        frames = clip.z.shape[0]
        j, i = rng.dirichlet(np.ones(len(names)), frames), rng.dirichlet(np.ones(len(targets)), frames)
        j[20:] = np.eye(len(names))[clip.info["intention"]] * 0.97 + 0.03 / len(names)   # decided: marks drawn
        posteriors.append({"j": j, "i": i})
    figure, _ = intentions_demo.draw_figure(clips, posteriors, posteriors, names)
    return figure, names, len(targets)


def colours_by_label(ax) -> dict:
    return {line.get_label(): to_rgba(line.get_color()) for line in ax.get_lines()
            if not line.get_label().startswith("_")}


def test_every_intention_and_target_has_one_colour_across_panels_and_none_is_shared():
    figure, names, num_targets = figure_of_every_intention()
    axes = np.array(figure.axes[:2 * len(names)]).reshape(2, len(names))
    intention = [{k: v for k, v in colours_by_label(ax).items() if k in names} for ax in axes[0]]
    reach = [{k: v for k, v in colours_by_label(ax).items() if k.startswith("reach ")} for ax in axes[1]]
    assert all(len(c) == len(names) for c in intention) and all(len(c) == num_targets for c in reach)
    assert all(c == intention[0] for c in intention) and all(c == reach[0] for c in reach)   # the same in every column
    palette = list(intention[0].values()) + list(reach[0].values())
    assert len(set(palette)) == len(palette)                     # no colour means two things
    # Decision marks take the decided intention's colour.
    for ax, clip_intention in zip(axes[0], range(len(names))):
        marks = [line for line in ax.get_lines() if line.get_marker() == "v" and line.get_label().startswith("_")]
        assert marks and all(to_rgba(m.get_color()) == intention[0][names[clip_intention]] for m in marks)


def test_the_figure_has_one_shared_legend_naming_every_colour_and_style():
    figure, names, num_targets = figure_of_every_intention()
    assert all(ax.get_legend() is None for ax in figure.axes)
    assert len(figure.legends) == 1
    texts = [t.get_text() for t in figure.legends[0].get_texts()]
    assert [f"intention {n}" for n in names] == texts[:len(names)]
    assert [f"reach {k} (target {k})" for k in range(num_targets)] == texts[len(names):len(names) + num_targets]
    assert {"SMC", "exact (switch-time bank)", "end of the first reach", "switch of action"} <= set(texts)
    legend_colours = [to_rgba(h.get_color()) for h in figure.legends[0].legend_handles[:len(names) + num_targets]]
    top = colours_by_label(figure.axes[0])
    assert legend_colours[:len(names)] == [top[n] for n in names]
