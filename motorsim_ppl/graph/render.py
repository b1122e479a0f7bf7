"""Rendering of the two-slice graph: DOT text and a matplotlib figure."""
from __future__ import annotations


def _edges(net):
    structure = net.validate()
    slice0 = set(structure.slice0)
    for name in structure.step_order:
        node = net.nodes[name]
        for ref in node.step_cpd().parents:
            yield (ref.name, 0 if ref.lag else 1), (name, 1)
        if name in slice0:
            for ref in node.slice0_cpd().parents:
                yield (ref.name, 0), (name, 0)


def to_dot(net) -> str:
    """Graphviz DOT of slice 0 and a generic slice t (observed nodes shaded)."""
    structure = net.validate()
    lines = [f'digraph "{net.name}" {{', "  rankdir=LR;"]
    for index, (label, names) in enumerate((("slice 0", structure.slice0), ("slice t", structure.step_order))):
        lines.append(f'  subgraph cluster_{index} {{ label="{label}";')
        for name in names:
            style = ', style=filled, fillcolor="#cccccc"' if net.nodes[name].observed else ""
            shape = "box" if type(net.nodes[name].space).__name__ == "Discrete" else "ellipse"
            suffix = "0" if index == 0 else "t"
            lines.append(f'    "{name}_{index}" [label="{name}_{suffix}", shape={shape}{style}];')
        lines.append("  }")
    for (parent, s0), (child, s1) in sorted(set(_edges(net))):
        lines.append(f'  "{parent}_{s0}" -> "{child}_{s1}";')
    lines.append("}")
    return "\n".join(lines) + "\n"


# Drawing units: one row per depth of a layer's slice graph; boxes sized from the longest label.
ROW_HEIGHT, BOX_HEIGHT, BOX_GAP, SLICE_GAP = 1.0, 0.56, 0.45, 1.6
INCHES_PER_UNIT = 0.85          # at 10 pt a label takes ~0.11 units a character
OBSERVED_FILL, LATENT_FILL, INPUT_FILL = "#c8c8c8", "white", "#eeeeee"


def node_layers(net) -> list[tuple[str, list[str]]]:
    """``[(layer name, node names)]`` top first: a ``Hierarchy``'s layers, else the prefixes before ``.``
    (``reach.z`` is in layer ``reach``), else one unnamed layer."""
    names = list(net.validate().step_order)
    groups: dict[str, list[str]] = {}
    for info in getattr(net, "layers", ()):
        groups[info.name] = [n for n in names if n in info.nodes]
    for name in names:
        if not any(name in members for members in groups.values()):
            groups.setdefault(name.rsplit(".", 1)[0] if "." in name else "", []).append(name)
    return [(layer, members) for layer, members in groups.items() if members]


def _depths(net) -> dict[str, int]:
    """Longest chain of same-slice parents above each node in slice ``t`` (its row within its layer)."""
    depth: dict[str, int] = {}
    for name in net.validate().step_order:            # topological: same-slice parents come first
        parents = [r.name for r in net.nodes[name].step_cpd().parents if not r.lag and r.name in depth]
        depth[name] = 1 + max((depth[p] for p in parents), default=-1)
    return depth


def layout(net) -> dict[tuple[str, int], tuple[float, float, float, float]]:
    """Node boxes ``{(name, slice): (x centre, y centre, width, height)}``, slice 0 and slice ``t`` (1).

    Rows: layers top first, and within a layer one row per depth of its slice graph; nodes of one
    row sit side by side, in declaration order. A node keeps its row in both slices, so an edge
    ``n[t-1] -> n`` runs level. Every box has the same size and no two overlap.
    """
    structure = net.validate()
    depth = _depths(net)
    width = max(1.2, 0.11 * (max(len(n) for n in structure.step_order) + 2) + 0.5)
    rows: list[list[str]] = []
    for _, members in node_layers(net):
        for level in sorted({depth[n] for n in members}):
            rows.append([n for n in members if depth[n] == level])
    block = max(len(row) for row in rows) * (width + BOX_GAP) - BOX_GAP
    boxes = {}
    for column, present in enumerate((set(structure.slice0), set(structure.step_order))):
        left = column * (block + SLICE_GAP)
        for index, row in enumerate(rows):
            for slot, name in enumerate(row):
                if name in present:
                    boxes[(name, column)] = (left + slot * (width + BOX_GAP) + width / 2, -index * ROW_HEIGHT,
                                             width, BOX_HEIGHT)
    return boxes


def _node_patch(net, name: str, box):
    from matplotlib.patches import Ellipse, Rectangle

    x, y, width, height = box
    node = net.nodes[name]
    fill = OBSERVED_FILL if node.observed else INPUT_FILL if node.input else LATENT_FILL
    if type(node.space).__name__ == "Discrete":
        return Rectangle((x - width / 2, y - height / 2), width, height, fc=fill, ec="black", lw=1.2, zorder=2)
    return Ellipse((x, y), width, height, fc=fill, ec="black", lw=1.2, zorder=2,
                   ls="--" if node.input else "-")


def _legend(ax, net) -> None:
    from matplotlib.lines import Line2D

    def handle(marker, fill, label, **style):
        return Line2D([], [], marker=marker, ms=11, mfc=fill, mec="black", ls="none", label=label, **style)

    handles = [handle("s", LATENT_FILL, "discrete node"), handle("o", LATENT_FILL, "real node"),
               handle("o", OBSERVED_FILL, "observed (shaded)")]
    if any(node.input for node in net.nodes.values()):
        handles.append(handle("o", INPUT_FILL, "input (dashed)"))
    ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, 0.0), ncol=len(handles), frameon=False,
              fontsize=9)


def draw(net, path=None, ax=None):
    """Draw slice 0 and a generic slice ``t`` of ``net``; save a PNG when ``path`` is given; the ``Axes``.

    Layout by slice and layer (``layout``): discrete nodes are boxes, real nodes ellipses, observed
    nodes shaded, with a legend saying so; a ``Hierarchy``'s layers (or ``name.`` prefixes) are
    labelled bands. Each node patch has gid ``"node:<name>:<slice>"`` and its label ``"label:<name>:<slice>"``.
    """
    from matplotlib.patches import Rectangle

    boxes = layout(net)
    layers = node_layers(net)
    lefts = [x - w / 2 for x, _, w, _ in boxes.values()]
    rights = [x + w / 2 for x, _, w, _ in boxes.values()]
    bottom = min(y for _, y, _, _ in boxes.values()) - ROW_HEIGHT / 2
    margin = 1.6 if len(layers) > 1 else 0.3
    xlim, ylim = (min(lefts) - margin, max(rights) + 0.3), (bottom, 0.9)
    if ax is None:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        figure = Figure(figsize=((xlim[1] - xlim[0]) * INCHES_PER_UNIT, (ylim[1] - ylim[0]) * INCHES_PER_UNIT))
        FigureCanvasAgg(figure)
        ax = figure.add_axes((0.0, 0.0, 1.0, 1.0))
    _nodes_and_edges(ax, net, boxes)
    if len(layers) > 1:
        _layer_bands(ax, layers, boxes, xlim, Rectangle)
    for column, label in enumerate(("slice 0", "slice t")):
        xs = [x for (_, c), (x, _, _, _) in boxes.items() if c == column]
        ax.text((min(xs) + max(xs)) / 2, 0.6, label, ha="center", va="center", fontsize=10, style="italic")
    ax.set_xlim(*xlim)
    ax.set_ylim(*ylim)
    ax.set_aspect("equal")
    ax.axis("off")
    ax.set_title(net.name, fontsize=11)
    _legend(ax, net)
    if path is not None:
        ax.figure.savefig(path, dpi=100, bbox_inches="tight")
    return ax


def _nodes_and_edges(ax, net, boxes) -> None:
    """Node patches with their labels (gids ``node:``/``label:<name>:<slice>``), then the edges between them."""
    from matplotlib.patches import FancyArrowPatch

    patches = {}
    for (name, column), box in boxes.items():
        patch = _node_patch(net, name, box)
        patch.set_gid(f"node:{name}:{column}")
        ax.add_patch(patch)
        patches[(name, column)] = patch
        ax.text(box[0], box[1], f"{name}$_{{{'0' if column == 0 else 't'}}}$", ha="center", va="center",
                fontsize=10, zorder=3, gid=f"label:{name}:{column}")
    for (parent, s0), (child, s1) in sorted(set(_edges(net))):
        start, end = boxes[(parent, s0)], boxes[(child, s1)]
        # Same slice and more than one row apart: bend, so the arrow passes beside the rows between.
        skips = s0 == s1 and abs(start[1] - end[1]) > ROW_HEIGHT * 1.5
        ax.add_patch(FancyArrowPatch(start[:2], end[:2], patchA=patches[(parent, s0)], patchB=patches[(child, s1)],
                                     arrowstyle="-|>", mutation_scale=11, color="#444", lw=1.0, zorder=1,
                                     connectionstyle="arc3,rad=0.3" if skips else "arc3"))


def _layer_bands(ax, layers, boxes, xlim, Rectangle) -> None:
    """A light band behind each layer's rows, named at the left."""
    for index, (layer, members) in enumerate(layers):
        ys = [y for (name, _), (_, y, _, _) in boxes.items() if name in members]
        top, low = max(ys) + ROW_HEIGHT / 2 - 0.05, min(ys) - ROW_HEIGHT / 2 + 0.05
        ax.add_patch(Rectangle((xlim[0] + 0.05, low), xlim[1] - xlim[0] - 0.1, top - low, zorder=0, lw=0,
                               fc="#f3f6fb" if index % 2 == 0 else "#fbf7f0"))
        ax.text(xlim[0] + 0.15, (top + low) / 2, layer or "(top level)", ha="left", va="center", fontsize=9,
                color="0.3", rotation=90)
