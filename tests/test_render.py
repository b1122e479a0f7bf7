"""``net.draw()``: layout by slice and layer, no overlapping node boxes, discrete vs real nodes, observed shaded.

Checked on the drawn figure itself: the window extents (pixels) of the node patches and their labels.
"""
from __future__ import annotations

import itertools

import numpy as np
import pytest
from matplotlib.colors import to_rgba
from matplotlib.patches import Ellipse, Rectangle
from test_layers import Chain  # a layer type written in a test: the stacked model to draw

import motorsim_ppl as msp
from motorsim_ppl.graph.layers import stack
from motorsim_ppl.graph.render import LATENT_FILL, OBSERVED_FILL, layout
from motorsim_ppl.models import demonstrators, intentions, manoeuvring, reaching

NETS = {
    "intentions": lambda: intentions.build(demonstrators.layout(3), {"pour": [0, 2], "drink": [0, 1]}),
    "intentions namespaced": lambda: intentions.build(demonstrators.layout(3), {"pour": [0, 2], "drink": [0, 1]},
                                                      namespaced=True, inverse="minimum_jerk"),
    "stacked chains": lambda: stack(Chain("top"), Chain("middle"), Chain("bottom", observed=True)),
    "reaching": lambda: reaching.build(demonstrators.layout(3)),
    "manoeuvring": lambda: manoeuvring.build(stay=0.9),
}


def drawn(net):
    ax = net.draw()
    renderer = ax.figure.canvas.get_renderer()
    ax.figure.canvas.draw()
    patches = {p.get_gid(): p for p in ax.patches if (p.get_gid() or "").startswith("node:")}
    labels = {t.get_gid(): t for t in ax.texts if (t.get_gid() or "").startswith("label:")}
    return ax, renderer, patches, labels


@pytest.mark.parametrize("which", list(NETS))
def test_no_two_node_boxes_overlap_and_labels_fit_their_boxes(which):
    net = NETS[which]()
    structure = net.validate()
    ax, renderer, patches, labels = drawn(net)
    assert len(patches) == len(structure.slice0) + len(structure.step_order) == len(labels)
    extents = {gid: p.get_window_extent(renderer) for gid, p in patches.items()}
    for (a, box_a), (b, box_b) in itertools.combinations(extents.items(), 2):
        assert not box_a.overlaps(box_b), f"{which}: {a} overlaps {b}"
    for gid, text in labels.items():
        box, label = extents[gid.replace("label:", "node:")], text.get_window_extent(renderer)
        assert box.x0 < label.x0 and label.x1 < box.x1 and box.y0 < label.y0 and label.y1 < box.y1, gid


@pytest.mark.parametrize("which", list(NETS))
def test_discrete_nodes_are_boxes_real_nodes_ellipses_observed_shaded_with_a_legend(which):
    net = NETS[which]()
    ax, _, patches, _ = drawn(net)
    for gid, patch in patches.items():
        node = net.nodes[gid.split(":")[1]]
        discrete = isinstance(node.space, msp.Discrete)
        assert isinstance(patch, Rectangle if discrete else Ellipse), gid
        expected = to_rgba(OBSERVED_FILL if node.observed else LATENT_FILL)
        assert np.allclose(patch.get_facecolor(), expected), gid
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert {"discrete node", "real node", "observed (shaded)"} <= set(legend)


def test_layout_keeps_a_node_on_its_row_in_both_slices_and_layers_in_order():
    net = intentions.build(demonstrators.layout(3), {"pour": [0, 2], "drink": [0, 1]}, namespaced=True)
    boxes = layout(net)
    for (name, column), (_, y, _, _) in boxes.items():
        if column == 0:
            assert boxes[(name, 1)][1] == y                      # n[t-1] -> n_t runs level
    intent = [y for (name, _), (_, y, _, _) in boxes.items() if name.startswith("intent.")]
    reach = [y for (name, _), (_, y, _, _) in boxes.items() if name.startswith("reach.")]
    assert min(intent) > max(reach)                              # the upper layer is drawn above
    # Parents sit above their same-slice children.
    for name in net.validate().step_order:
        for ref in net.nodes[name].step_cpd().parents:
            if not ref.lag:
                assert boxes[(ref.name, 1)][1] > boxes[(name, 1)][1]


def test_draw_writes_a_png(tmp_path):
    path = tmp_path / "graph.png"
    NETS["intentions"]().draw(path)
    assert path.read_bytes()[:4] == b"\x89PNG"
