"""A brute-force oracle for small discrete DBNs: enumerate every joint hidden trajectory.

Independent of the engines under test: it reads a plain spec (numpy tables),
re-derives slice-0 membership from the DBN semantics (a node is in slice 0 when
it has an ``init`` CPD, or when its ``cpd`` has no ``[t-1]`` parent and all its
parents are in slice 0), evaluates ``Table``/``Persist``/``Sticky`` from their
definitions, and sums over all trajectories of the hidden values (latent nodes
and missing observations, ``-1``) to get filtering marginals, smoothing
marginals and the log-evidence.

Spec: ``{"name": str, "nodes": [node, ...]}`` in topological order, each node
``{"name", "card", "observed", "init": None | {"parents": [...], "table": array},
"cpd": None | {"family": "Table", "parents": [...], "table": array} | {"family": "Persist"}
| {"family": "Sticky", "stay": float}}``; parents are ``"name"`` or ``"name[t-1]"``.
"""
from __future__ import annotations

import itertools

import numpy as np

import motorsim_ppl as msp
from motorsim_ppl import cpd as cpds


def parse(parent: str) -> tuple[str, int]:
    return (parent[:-5], 1) if parent.endswith("[t-1]") else (parent, 0)


def slice0_members(spec) -> list[str]:
    nodes = {n["name"]: n for n in spec["nodes"]}
    members: dict[str, bool] = {}

    def member(name):
        if name not in members:
            node = nodes[name]
            if node["init"] is not None:
                members[name] = True
            else:
                parents = [parse(p) for p in node["cpd"].get("parents", [])]
                members[name] = node["cpd"]["family"] == "Table" and all(
                    lag == 0 and member(p) for p, lag in parents)
        return members[name]

    return [n["name"] for n in spec["nodes"] if member(n["name"])]


def _probability(node, first: bool, value, current: dict, previous: dict) -> np.ndarray:
    """``p(node = value | parents)`` for arrays of configurations (numpy, vectorised)."""
    name = node["name"]
    law = node["init"] if first and node["init"] is not None else node["cpd"]
    family = "Persist" if law is None else law.get("family", "Table")
    if first or family == "Table":
        index = [current[p] if lag == 0 else previous[p] for p, lag in map(parse, law["parents"])]
        return law["table"][(*index, value)]
    keep = (value == previous[name]).astype(np.float64)
    if family == "Persist":
        return keep
    if node["init"] is None:
        redraw = np.full(value.shape, 1.0 / node["card"])
    else:
        redraw = node["init"]["table"][(*[current[p] for p in node["init"]["parents"]], value)]
    return law["stay"] * keep + (1 - law["stay"]) * redraw


def _slice_configurations(spec, present_nodes, frame_obs) -> list[dict]:
    """Every assignment of one slice consistent with its evidence."""
    choices = []
    for node in spec["nodes"]:
        if node["name"] not in present_nodes:
            continue
        value = frame_obs.get(node["name"], -1)
        choices.append([value] if node["observed"] and value >= 0 else range(node["card"]))
    names = [n["name"] for n in spec["nodes"] if n["name"] in present_nodes]
    return [dict(zip(names, combo)) for combo in itertools.product(*choices)]


def brute_force(spec, observations: dict, max_trajectories: int = 4_000_000) -> dict:
    """Exact answers by enumeration; ``observations[name]`` is ``(T,)`` ints with ``-1`` missing.

    Returns ``{"filter": {name: (T, K)}, "smooth": {name: (T, K)}, "log_evidence": float,
    "log_increments": (T,)}``; a node absent from slice 0 reads NaN at frame 0.
    An observation of a node absent from slice 0 at frame 0 is ignored (the node does not exist there).
    """
    frames = len(next(iter(observations.values())))
    first_nodes = set(slice0_members(spec))
    all_nodes = {n["name"] for n in spec["nodes"]}
    slices = []
    for t in range(frames):
        frame_obs = {k: int(v[t]) for k, v in observations.items()}
        configs = _slice_configurations(spec, first_nodes if t == 0 else all_nodes, frame_obs)
        slices.append({n: np.array([c.get(n, -1) for c in configs]) for n in all_nodes})
    counts = [len(next(iter(s.values()))) for s in slices]
    total = int(np.prod(counts, dtype=np.float64))
    if total > max_trajectories:
        raise ValueError(f"{total} trajectories exceed the oracle's budget {max_trajectories}")
    # Per-slice log factors: log f_0[a] and log f_t[a_prev, a] by explicit evaluation of every CPD.
    log_factors = []
    for t, configs in enumerate(slices):
        present = first_nodes if t == 0 else all_nodes
        if t == 0:
            current, previous = configs, {}
        else:
            grid_prev, grid_cur = np.meshgrid(np.arange(counts[t - 1]), np.arange(counts[t]), indexing="ij")
            current = {n: v[grid_cur] for n, v in configs.items()}
            previous = {n: v[grid_prev] for n, v in slices[t - 1].items()}
        probability = np.ones(next(iter(current.values())).shape)
        for node in spec["nodes"]:
            if node["name"] in present:
                probability = probability * _probability(node, t == 0, current[node["name"]], current, previous)
        with np.errstate(divide="ignore"):
            log_factors.append(np.log(probability))
    index = np.indices(counts).reshape(frames, -1)                  # (T, N): every trajectory
    per_slice = [log_factors[0][index[0]]] + [log_factors[t][index[t - 1], index[t]] for t in range(1, frames)]
    prefix = np.cumsum(np.stack(per_slice), axis=0)                  # (T, N)
    out = {"filter": {}, "smooth": {}}
    suffix_counts = [np.prod(counts[t + 1:], dtype=np.float64) for t in range(frames)]
    log_prefix_evidence = np.array([_logsumexp(prefix[t]) - np.log(suffix_counts[t]) for t in range(frames)])
    for node in spec["nodes"]:
        if node["observed"]:
            continue
        name, card = node["name"], node["card"]
        for kind, weights_at in (("filter", lambda t: prefix[t]), ("smooth", lambda t: prefix[-1])):
            table = np.full((frames, card), np.nan)
            for t in range(frames):
                values = slices[t][name][index[t]]
                if t == 0 and name not in first_nodes:
                    continue
                weight = np.exp(weights_at(t) - weights_at(t).max())
                table[t] = np.bincount(values, weights=weight, minlength=card) / weight.sum()
            out[kind][name] = table
    out["log_evidence"] = float(log_prefix_evidence[-1])
    out["log_increments"] = np.diff(np.concatenate([[0.0], log_prefix_evidence]))
    return out


def _logsumexp(x: np.ndarray) -> float:
    top = np.max(x)
    return float(top + np.log(np.exp(x - top).sum())) if np.isfinite(top) else float(top)


# ---------------------------------------------------------------------------------
# Random specs and their DBNs
# ---------------------------------------------------------------------------------
def _table(rng, shape) -> np.ndarray:
    table = rng.dirichlet(np.full(shape[-1], 0.8), size=shape[:-1])
    return table.reshape(shape)


def random_spec(rng: np.random.Generator, hidden: int | None = None, observed: int | None = None) -> dict:
    """A random discrete DBN: 2-3 hidden nodes (<= 3 states), 1-2 observed, intra- and inter-slice edges.

    Hidden nodes may have no init (then they are absent from slice 0 when they
    read a previous slice), or follow ``Persist`` / ``Sticky``.
    """
    hidden = int(rng.integers(2, 4)) if hidden is None else hidden
    observed = int(rng.integers(1, 3)) if observed is None else observed
    nodes, cards, with_init = [], {}, []
    for j in range(hidden):
        name, card = f"h{j}", int(rng.integers(2, 4))
        cards[name] = card
        has_init = j == 0 or rng.random() < 0.7
        init = None
        if has_init:
            init_parents = [p for p in with_init if rng.random() < 0.5][:2]
            init = {"parents": init_parents, "table": _table(rng, [cards[p] for p in init_parents] + [card])}
        family = rng.choice(["Table", "Table", "Table", "Sticky", "Persist"]) if has_init else "Table"
        if family == "Persist":
            law = {"family": "Persist"}
        elif family == "Sticky":
            law = {"family": "Sticky", "stay": float(rng.uniform(0.5, 0.95))}
        else:
            lag = [f"{p}[t-1]" for p in with_init + ([name] if has_init else []) if rng.random() < 0.6]
            intra = [f"h{i}" for i in range(j) if rng.random() < 0.5]
            if j > 0 and not (lag or intra):
                intra = [f"h{j - 1}"]
            parents = (lag + intra)[:3]
            law = {"family": "Table", "parents": parents,
                   "table": _table(rng, [cards[parse(p)[0]] for p in parents] + [card])}
        nodes.append({"name": name, "card": card, "observed": False, "init": init, "cpd": law})
        if has_init:
            with_init.append(name)
    for k in range(observed):
        card = int(rng.integers(2, 4))
        parents = sorted({f"h{int(i)}" for i in rng.choice(hidden, size=int(rng.integers(1, 3)))})
        if rng.random() < 0.3:
            parents.append(f"{with_init[0]}[t-1]")
        table = _table(rng, [cards[parse(p)[0]] for p in parents] + [card])
        nodes.append({"name": f"o{k}", "card": card, "observed": True, "init": None,
                      "cpd": {"family": "Table", "parents": parents, "table": table}})
    return {"name": "random", "nodes": nodes}


def build_net(spec) -> msp.DBN:
    """The declared ``msp.DBN`` of a spec."""
    net = msp.DBN(spec["name"])
    for node in spec["nodes"]:
        init = None if node["init"] is None else cpds.Table(node["init"]["table"], given=node["init"]["parents"])
        law = node["cpd"]
        if law is None:
            step = None
        elif law["family"] == "Persist":
            step = cpds.Persist()
        elif law["family"] == "Sticky":
            step = cpds.Sticky(law["stay"])
        else:
            step = cpds.Table(law["table"], given=law["parents"])
        net.node(node["name"], msp.Discrete(node["card"]), cpd=step, init=init, observed=node["observed"])
    return net


def random_observations(net, frames: int, rng: np.random.Generator, missing: float = 0.2) -> dict:
    """Observations simulated from ``net`` with a fraction ``missing`` of frames set to ``-1``."""
    sample = msp.simulate(net, frames, seed=int(rng.integers(2**31)))
    out = {}
    for name in net.validate().observed:
        values = sample[name].numpy().astype(np.int64).copy()
        values[rng.random(frames) < missing] = -1
        out[name] = values
    return out


def fitting_frames(spec, observations: dict, budget: int = 2_000_000) -> int:
    """The most leading frames whose trajectories the oracle can enumerate within ``budget``."""
    frames = len(next(iter(observations.values())))
    for length in range(frames, 0, -1):
        try:
            brute_force_count(spec, {k: v[:length] for k, v in observations.items()}, budget)
            return length
        except ValueError:
            continue
    return 0


def brute_force_count(spec, observations: dict, budget: int) -> int:
    first_nodes, all_nodes = set(slice0_members(spec)), {n["name"] for n in spec["nodes"]}
    frames = len(next(iter(observations.values())))
    total = 1
    for t in range(frames):
        frame_obs = {k: int(v[t]) for k, v in observations.items()}
        total *= len(_slice_configurations(spec, first_nodes if t == 0 else all_nodes, frame_obs))
        if total > budget:
            raise ValueError("over budget")
    return total
