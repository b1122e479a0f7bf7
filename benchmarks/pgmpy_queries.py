"""Which pgmpy ``DBNInference`` queries are right: pgmpy's own test cases and random queries vs brute force.

    python benchmarks/pgmpy_queries.py [--queries 300] [--seed 0]

The two DBNs of pgmpy's ``tests/test_inference/test_dbn_inference.py`` (Z -> X, Z -> Y and
Z -> X -> Y, ``Z[t-1] -> Z``) are unrolled to ``T`` slices and every joint assignment is
enumerated (``2^(3T)`` states): ``p(v_s | evidence at slices <= s)`` is then a sum, the
brute-force answer to ``forward_inference`` (it filters: a variable at slice ``s`` sees the
evidence up to ``s``). Checked:

* every value pgmpy's tests assert, against brute force;
* random queries (``T`` of 3 or 4, a random part of the ``Y`` slices observed), each returned
  marginal classed by the query's pattern: all variables in one slice, or several slices; and for
  several, whether a variable at an *intermediate* slice ``1 <= s' < s`` stands before it.

A marginal is wrong when it is more than 1e-9 from brute force. pgmpy is a benchmark-only
dependency (``pip install -e ".[bench]"``). Shapes: marginals ``(card,)``.
"""
from __future__ import annotations

import argparse
import warnings

import numpy as np

TOLERANCE = 1e-9
# pgmpy's test file: (model, query variables, evidence, expected values), forward inference only.
PGMPY_FORWARD_CASES = [
    (1, [("X", 0)], {}, {("X", 0): [0.84, 0.16]}),
    (1, [("X", 0), ("Y", 0)], {}, {("X", 0): [0.84, 0.16], ("Y", 0): [0.6, 0.4]}),
    (1, [("Z", 1)], {("Y", 0): 0, ("Y", 1): 0}, {("Z", 1): [0.95080214, 0.04919786]}),
    (2, [("X", 2)], {("Y", 0): 1, ("Y", 1): 0, ("Y", 2): 1}, {("X", 2): [0.76738736, 0.23261264]}),
    (1, [("Z", 1), ("X", 1)], {("Y", 0): 0, ("Y", 1): 0},
     {("Z", 1): [0.95080214, 0.04919786], ("X", 1): [0.88524064, 0.11475936]}),
]


def pgmpy_test_models():
    """The two DBNs of pgmpy's ``test_dbn_inference.py``, as ``{1: DynamicBayesianNetwork, 2: ...}``."""
    warnings.filterwarnings("ignore", category=FutureWarning, module="pgmpy")
    from pgmpy.factors.discrete import TabularCPD
    from pgmpy.models import DynamicBayesianNetwork

    first = DynamicBayesianNetwork()
    first.add_edges_from([(("Z", 0), ("X", 0)), (("Z", 0), ("Y", 0)), (("Z", 0), ("Z", 1))])
    first.add_cpds(TabularCPD(("Z", 0), 2, [[0.8], [0.2]]),
                   TabularCPD(("Z", 1), 2, [[0.9, 0.1], [0.1, 0.9]], [("Z", 0)], [2]),
                   TabularCPD(("X", 0), 2, [[0.9, 0.6], [0.1, 0.4]], [("Z", 0)], [2]),
                   TabularCPD(("Y", 0), 2, [[0.7, 0.2], [0.3, 0.8]], [("Z", 0)], [2]))
    second = DynamicBayesianNetwork()
    second.add_edges_from([(("Z", 0), ("X", 0)), (("X", 0), ("Y", 0)), (("Z", 0), ("Z", 1))])
    second.add_cpds(TabularCPD(("X", 0), 2, [[0.6, 0.9], [0.4, 0.1]], [("Z", 0)], [2]),
                    TabularCPD(("Y", 0), 2, [[0.2, 0.3], [0.8, 0.7]], [("X", 0)], [2]),
                    TabularCPD(("Z", 1), 2, [[0.4, 0.7], [0.6, 0.3]], [("Z", 0)], [2]),
                    TabularCPD(("Z", 0), 2, [[0.5], [0.5]]))
    for model in (first, second):
        model.initialize_initial_state()
    return {1: first, 2: second}


def unrolled_joint(model, slices: int) -> tuple[np.ndarray, list]:
    """``(joint probability (2,)*V, variables [(name, slice)])`` of ``model`` unrolled to ``slices`` slices.

    Slice 0 takes the ``(name, 0)`` CPDs; slice ``t >= 1`` the ``(name, 1)`` ones, their ``(v, 0)``
    parents read at ``t - 1`` and ``(v, 1)`` parents at ``t``.
    """
    names = sorted({node for node, _ in model.nodes()})
    variables = [(n, t) for t in range(slices) for n in names]
    index = {v: i for i, v in enumerate(variables)}
    operands = []
    for t in range(slices):
        for name in names:
            cpd = model.get_cpds((name, 0 if t == 0 else 1))
            scope = [(v, t if t == 0 else t - 1 + lag) for v, lag in cpd.variables]
            operands += [cpd.values, [index[v] for v in scope]]
    joint = np.einsum(*operands, list(range(len(variables))))
    return joint, variables


def brute_force(model, query: list, evidence: dict) -> dict:
    """``{v: p(v | evidence at slices <= slice of v)}`` by enumeration of the unrolled joint."""
    slices = 1 + max(t for _, t in list(query) + list(evidence))
    joint, variables = unrolled_joint(model, slices)
    out = {}
    for variable in query:
        seen = {v: value for v, value in evidence.items() if v[1] <= variable[1]}
        table = joint
        for position, v in enumerate(variables):
            if v in seen:
                table = np.take(table, [seen[v]], axis=position)
        keep = variables.index(variable)
        marginal = table.sum(tuple(i for i in range(table.ndim) if i != keep))
        out[variable] = marginal / marginal.sum()
    return out


def pgmpy_answers(model, query: list, evidence: dict) -> dict:
    warnings.filterwarnings("ignore", category=FutureWarning, module="pgmpy")
    from pgmpy.inference import DBNInference

    result = DBNInference(model).forward_inference(query, evidence)
    return {v: np.asarray(result[v].values, dtype=float) for v in query}


def pattern(query: list, variable) -> str:
    """How ``variable`` stands in ``query``: one slice, several slices, or after an intermediate slice."""
    slices = {t for _, t in query}
    if len(slices) == 1:
        return "single-slice query"
    if any(1 <= t < variable[1] for t in slices):
        return "multi-slice, after an intermediate slice s' >= 1"
    return "multi-slice, no intermediate slice before it"


def random_queries(count: int, seed: int):
    """``(model number, query, evidence)``: ``T`` in {3, 4}, each ``Y`` slice observed with probability 0.7."""
    rng = np.random.default_rng(seed)
    for _ in range(count):
        number, slices = int(rng.integers(1, 3)), int(rng.integers(3, 5))
        evidence = {("Y", t): int(rng.integers(2)) for t in range(slices) if rng.random() < 0.7}
        hidden = [(n, t) for t in range(slices) for n in ("X", "Z")]
        size = int(rng.integers(1, 5))
        query = [hidden[i] for i in sorted(rng.choice(len(hidden), size, replace=False))]
        yield number, query, evidence


def check(queries: int, seed: int) -> dict:
    """Figures: pgmpy's own asserted values, and random query marginals wrong per pattern."""
    models = pgmpy_test_models()
    asserted = []
    for number, query, evidence, expected in PGMPY_FORWARD_CASES:
        exact, answers = brute_force(models[number], query, evidence), pgmpy_answers(models[number], query, evidence)
        for variable, values in expected.items():
            asserted.append({"model": number, "variable": variable, "pgmpy": answers[variable],
                             "brute_force": exact[variable], "asserted": np.array(values)})
    by_pattern: dict = {}
    example = None
    for number, query, evidence in random_queries(queries, seed):
        exact, answers = brute_force(models[number], query, evidence), pgmpy_answers(models[number], query, evidence)
        for variable in query:
            error = float(np.abs(answers[variable] - exact[variable]).max())
            row = by_pattern.setdefault(pattern(query, variable), {"marginals": 0, "wrong": 0, "max_error": 0.0})
            row["marginals"] += 1
            row["wrong"] += error > TOLERANCE
            row["max_error"] = max(row["max_error"], error)
            if error > TOLERANCE and example is None:
                alone = pgmpy_answers(models[number], [variable], evidence)[variable]
                example = (number, query, evidence, variable, answers[variable], exact[variable], alone)
    # The example of issue 17: X2 right alone, wrong after X1 in the same query.
    query, evidence = [("X", 1), ("X", 2)], {("Y", 0): 1, ("Y", 1): 0, ("Y", 2): 1}
    target = ("X", 2)
    issue = (2, query, evidence, target, pgmpy_answers(models[2], query, evidence)[target],
             brute_force(models[2], query, evidence)[target], pgmpy_answers(models[2], [target], evidence)[target])
    return {"asserted": asserted, "by_pattern": by_pattern, "example": example, "issue_example": issue,
            "queries": queries}


def _name(variable) -> str:
    return f"{variable[0]}{variable[1]}"


def summary(result: dict) -> str:
    """One paragraph stating the claim as measured."""
    asserted = result["asserted"]
    right = sum(np.abs(a["pgmpy"] - a["brute_force"]).max() <= 1e-8 for a in asserted)
    tests_hold = sum(np.abs(a["asserted"] - a["brute_force"]).max() <= 1e-6 for a in asserted)
    rows = []
    for name, row in sorted(result["by_pattern"].items()):
        rows.append(f"{name}: {row['wrong']} of {row['marginals']} marginals wrong (max error {row['max_error']:.2g})")
    text = (f"pgmpy's own forward-inference test values: {right} of {len(asserted)} pgmpy answers equal brute force "
            f"(and {tests_hold} of {len(asserted)} asserted values hold). {result['queries']} random queries on "
            f"its two test DBNs: " + "; ".join(rows) + ".")
    for example in (result["issue_example"], result["example"]):
        if example is None:
            continue
        number, query, evidence, variable, got, exact, alone = example
        evidence_text = ", ".join(f"{_name(v)}: {value}" for v, value in evidence.items())
        text += (f" E.g. model {number}: `forward_inference([{', '.join(map(_name, query))}], {{{evidence_text}}})` "
                 f"gives {_name(variable)} = {got[0]:.5f} instead of {exact[0]:.5f}; queried alone, "
                 f"{alone[0]:.5f}.")
    return text


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--queries", type=int, default=300)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    result = check(args.queries, args.seed)
    print(summary(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
