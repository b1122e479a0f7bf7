"""Package layout: no import cycle, no private name read across modules, the engine-program contract complete.

The import graph is read from the source with ``ast`` (every ``import`` statement, at module
level or inside a function: a deferred import is still a dependency), so a cycle is caught
before it bites at import time.
"""
import ast
import inspect
from pathlib import Path

import networkx as nx

import motorsim_ppl
from motorsim_ppl.compiler.programs import SlicePrograms
from motorsim_ppl.inference.smc import Program

PACKAGE = Path(motorsim_ppl.__file__).resolve().parent


def modules() -> dict:
    """``{dotted module name: path}`` of every module of the package."""
    found = {}
    for path in PACKAGE.rglob("*.py"):
        parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        found[".".join(parts)] = path
    return found


def imported(module: str, path: Path, known: dict) -> set:
    """The package modules ``module`` imports (``from pkg import submodule`` counts as the submodule only)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names if alias.name in known)
        elif isinstance(node, ast.ImportFrom) and node.module != "__future__":
            if node.level:
                base = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
                base = base[:len(base) - node.level + 1]
                prefix = ".".join(base + ([node.module] if node.module else []))
            else:
                prefix = node.module
            submodules = {f"{prefix}.{alias.name}" for alias in node.names} & set(known)
            out.update(submodules)
            if len(submodules) < len(node.names) and prefix in known:
                out.add(prefix)
    out.discard(module)
    return out


def import_graph() -> nx.DiGraph:
    known = modules()
    graph = nx.DiGraph()
    graph.add_nodes_from(known)
    graph.add_edges_from((module, dep) for module, path in known.items() for dep in imported(module, path, known))
    return graph


def test_the_import_graph_has_no_cycle():
    cycles = list(nx.simple_cycles(import_graph()))
    assert not cycles, "import cycles: " + "; ".join(" -> ".join(c + [c[0]]) for c in cycles[:5])


def test_the_walker_sees_a_cycle_when_there_is_one():
    # The check has power: an edge back from a low module to a high one closes a cycle.
    graph = import_graph()
    assert graph.has_edge("motorsim_ppl.compiler.compile", "motorsim_ppl.compiler.planning")
    graph.add_edge("motorsim_ppl.compiler.planning", "motorsim_ppl.compiler.compile")
    assert list(nx.simple_cycles(graph))


def test_inference_never_imports_graph():
    graph = import_graph()
    bad = [(a, b) for a, b in graph.edges if a.startswith("motorsim_ppl.inference") and
           b.startswith("motorsim_ppl.graph")]
    assert not bad, bad


# The pipeline, declaration -> compiler -> engine -> readouts, as import rules: package -> packages it never imports.
LAYERS = {
    "graph": ("compiler", "inference", "readout", "interop", "models", "experiments", "learning", "live"),
    "inference": ("graph", "compiler", "readout", "interop", "models", "experiments", "learning", "live"),
    "compiler": ("readout", "models", "experiments", "learning", "live"),
    "readout": ("graph", "compiler", "inference", "models", "experiments", "learning", "live"),
}
# What may sit loose at the package root: the public entry module, the CLI and shared leaves.
ROOT_MODULES = {"motorsim_ppl", "motorsim_ppl.cli", "motorsim_ppl.cpd", "motorsim_ppl.errors", "motorsim_ppl.shapes"}


def layer_violations(graph: nx.DiGraph) -> list:
    bad = []
    for source, target in graph.edges:
        parts, target_parts = source.split("."), target.split(".")
        if len(parts) > 1 and len(target_parts) > 1 and parts[1] in LAYERS and target_parts[1] in LAYERS[parts[1]]:
            bad.append(f"{source} imports {target}")
    return bad


def test_each_layer_imports_only_the_layers_below_it():
    bad = layer_violations(import_graph())
    assert not bad, bad


def test_the_layer_check_has_power():
    graph = import_graph()
    graph.add_edge("motorsim_ppl.inference.smc", "motorsim_ppl.compiler.planning")
    assert layer_violations(graph) == ["motorsim_ppl.inference.smc imports motorsim_ppl.compiler.planning"]


def test_nothing_but_entry_points_sits_loose_at_the_package_root():
    loose = {name for name in modules() if name.count(".") <= 1 and not (PACKAGE / name.split(".")[-1]).is_dir()}
    assert loose <= ROOT_MODULES, f"move {sorted(loose - ROOT_MODULES)} into the package of its stage"


# Private names of third-party objects with no public spelling (not ours to fix).
THIRD_PARTY = {"_num_particles": "pyro.infer.smcfilter.SMCState keeps its particle count only there",
               "_locator_classes": "numba's cache implementation lists its locators only there (inference/jit/caching)",
               "_CacheLocator": "numba's cache locator base class has no public name",
               "_CacheImpl": "numba's cache implementation before it was named CacheImpl"}


def private_reads(path: Path) -> list:
    """``obj._name`` reads (``obj`` not ``self``/``cls``) of names the module itself never defines or assigns,
    and ``from m import _name`` of another module's private name."""
    tree = ast.parse(path.read_text())
    defined = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            defined.add(node.name)
        elif isinstance(node, ast.Attribute) and isinstance(node.ctx, ast.Store):
            defined.add(node.attr)
        elif isinstance(node, ast.Name) and isinstance(node.ctx, ast.Store):
            defined.add(node.id)
        elif isinstance(node, ast.keyword) and node.arg:
            defined.add(node.arg)
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and isinstance(node.ctx, ast.Load):
            name = node.attr
            if name.startswith("_") and not name.startswith("__") and name not in defined | set(THIRD_PARTY):
                owner = node.value
                if not (isinstance(owner, ast.Name) and owner.id in ("self", "cls")):
                    found.append(f"{path.name}:{node.lineno} reads .{name}")
        elif isinstance(node, ast.ImportFrom) and node.module != "__future__":
            for alias in node.names:
                if alias.name.startswith("_") and not alias.name.startswith("__"):
                    found.append(f"{path.name}:{node.lineno} imports {alias.name}")
    return found


def test_no_module_reads_another_modules_private_names():
    found = [hit for path in sorted(PACKAGE.rglob("*.py")) for hit in private_reads(path)]
    assert not found, found


def test_the_private_name_check_has_power(tmp_path):
    source = tmp_path / "reader.py"
    source.write_text("from .cpd import _tensor\n\ndef f(program, frame):\n    return program._checked(frame)\n")
    assert len(private_reads(source)) == 2


def test_slice_programs_implement_the_whole_program_protocol():
    members = [name for name in dir(Program) if not name.startswith("_")] + list(Program.__annotations__)
    assert {"split_frames", "frame_streams", "checked_frame", "propagate", "summarise", "finalize", "move_dim",
            "sort_keys", "discrete_cards", "real_dims", "method"} <= set(members)
    missing = [name for name in members if not hasattr(SlicePrograms, name) and
               name not in inspect.signature(SlicePrograms.__init__).parameters and name not in
               ("discrete_cards", "real_dims")]
    assert not missing, f"SlicePrograms lacks {missing}"
    from motorsim_ppl.models import demonstrators, reaching
    net = reaching.build(demonstrators.layout(3))
    program = motorsim_ppl.compile_reference(net, proposal="optimal").program
    assert isinstance(program, Program)
    for name in members:
        assert hasattr(program, name), name
