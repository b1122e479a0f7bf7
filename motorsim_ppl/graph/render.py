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


def draw(net, path=None, ax=None):
    import matplotlib

    if path is not None:
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    structure = net.validate()
    if ax is None:
        _, ax = plt.subplots(figsize=(6, 1 + 0.8 * len(structure.step_order)))
    position = {}
    for column, names in enumerate((structure.slice0, structure.step_order)):
        for row, name in enumerate(structure.step_order):
            if name in names:
                position[(name, column)] = (column * 3.0, -row)
    for (parent, s0), (child, s1) in set(_edges(net)):
        (x0, y0), (x1, y1) = position[(parent, s0)], position[(child, s1)]
        ax.annotate("", xy=(x1, y1), xytext=(x0, y0),
                    arrowprops=dict(arrowstyle="->", shrinkA=14, shrinkB=14, color="#444",
                                    connectionstyle="arc3,rad=0.25" if s0 == s1 and x0 == x1 else "arc3"))
    for (name, column), (x, y) in position.items():
        observed = net.nodes[name].observed
        ax.text(x, y, f"{name}$_{{{'0' if column == 0 else 't'}}}$", ha="center", va="center", fontsize=12,
                bbox=dict(boxstyle="circle", fc="#ccc" if observed else "white", ec="black"))
    ax.set_xlim(-1, 4)
    ax.set_ylim(-len(structure.step_order), 1)
    ax.set_title(f"{net.name}: slice 0 | slice t")
    ax.axis("off")
    if path is not None:
        ax.figure.savefig(path, dpi=100, bbox_inches="tight")
        plt.close(ax.figure)
    return ax
