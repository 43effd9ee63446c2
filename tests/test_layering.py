"""The import graph of ``mreg``: no cycles, and no module imports one from a layer above its own.

The graph is read with ``ast`` from every module under mreg/ (module-level and function-level
imports alike, ``__import__("mreg....")`` included): an edge a -> b for each ``import b`` /
``from b import x`` / ``from p import b`` in a. Layers, top to bottom (a module may import
from its own layer or any layer below):

1. ``cli``, ``__main__``: the ``mreg`` command
2. ``demo``, ``report``: ``mreg demo`` and its report
3. ``tracking``: the online pipeline and ``mreg track``
4. ``inference``: trained networks loaded for inference
5. ``train``, ``configs``: training and evaluation; the commands' default configs (pure data over
   the config types of the layers below; read by path, ``train`` reads ``configs/dataset.py``)
6. ``data``: labelling, augmentation, datasets
7. ``registration``: ICP, the bone model, the accept/reject decision. It sits above ``sim``:
   the bone model uses the femur's anatomical frame and the decision the D415 noise model, the
   twin's knowledge of the anatomy and of the sensor; ``sim`` never imports registration.
8. ``sim``: the digital twin
9. ``io``: frames, frame records, frame sources, RealSense (frame records deproject with
   ``geometry.camera``, so io sits above geometry)
10. ``geometry``: SE(3), camera, pose errors
11. ``models``, ``metrics``, ``config``, ``cpu``: leaves

``REGISTRATION_FROM_SIM`` pins the edges from registration into the simulator.
"""

import ast
from pathlib import Path

MREG = Path(__file__).resolve().parents[1] / "mreg"

LAYERS = (
    ("mreg.cli", "mreg.__main__"),
    ("mreg.demo", "mreg.report"),
    ("mreg.tracking",),
    ("mreg.inference",),
    ("mreg.train", "mreg.configs"),
    ("mreg.data",),
    ("mreg.registration",),
    ("mreg.sim",),
    ("mreg.io",),
    ("mreg.geometry",),
    ("mreg.models", "mreg.metrics", "mreg.config", "mreg.cpu"),
)

# What registration takes from the simulator (layer 7 -> 8), pinned so that it only shrinks.
REGISTRATION_FROM_SIM = {
    ("mreg.registration.bone_model", "mreg.sim.femur_frame"),  # the femur's anatomical frame
    ("mreg.registration.decision", "mreg.sim.d415"),  # the D415 noise model (expected_depth_noise_mm)
    ("mreg.registration.synthetic", "mreg.sim.motion"),  # directions uniform on a cap (sample_cap)
}

def _modules():
    out = {}
    for path in MREG.rglob("*.py"):
        parts = list(path.relative_to(MREG.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def _owner(name, modules):
    """The module ``name`` refers to: itself, else its closest enclosing module or package."""
    while name and name not in modules:
        name = name.rpartition(".")[0]
    return name


def import_graph():
    """{module: set of mreg modules it imports}."""
    modules = _modules()
    graph = {m: set() for m in modules}
    for module, path in modules.items():
        package = module if path.name == "__init__.py" else module.rpartition(".")[0]
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            targets = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    head = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join(head + ([base] if base else []))
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]
            elif (isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "__import__"
                  and node.args and isinstance(node.args[0], ast.Constant)):
                targets = [node.args[0].value]
            for t in targets:
                if t == "mreg" or t.startswith("mreg."):
                    owner = _owner(t, modules)
                    if owner and owner != module:
                        graph[module].add(owner)
    return graph


def layer_of(module):
    best = None
    for i, names in enumerate(LAYERS):
        for name in names:
            if (module == name or module.startswith(name + ".")) and (best is None or len(name) > len(best[1])):
                best = (i, name)
    assert best is not None, f"{module} is in no layer: add it to LAYERS"
    return best[0]


def _cycles(graph):
    """The strongly connected components with more than one module (Tarjan), as sorted tuples."""
    index, low, stack, on_stack, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                out.append(tuple(sorted(component)))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return set(out)


def test_the_graph_sees_module_and_function_level_imports():
    graph = import_graph()
    assert "mreg.config" in graph["mreg.cli"]  # module level
    assert "mreg.config" in graph["mreg.registration.register_cli"]  # function level (UserError)
    assert "mreg.registration.register_cli" in graph["mreg.cli"]  # __import__
    assert "mreg.sim.anatomy" in graph["mreg.sim.capture"]  # from mreg.sim import anatomy


def test_no_module_imports_from_a_higher_layer():
    graph = import_graph()
    upward = sorted((a, b) for a, targets in graph.items() for b in targets if layer_of(b) < layer_of(a))
    assert not upward, "imports from a higher layer:\n" + "\n".join(f"{a} -> {b}" for a, b in upward)


def test_registration_takes_from_the_simulator_only_what_is_listed():
    graph = import_graph()
    edges = {(a, b) for a, targets in graph.items() for b in targets
             if a.startswith("mreg.registration.") and b.startswith("mreg.sim")}
    assert edges - REGISTRATION_FROM_SIM == set(), "registration imports more of the simulator"
    assert REGISTRATION_FROM_SIM - edges == set(), "REGISTRATION_FROM_SIM lists imports that are gone (remove them)"


def test_no_import_cycles():
    cycles = sorted(_cycles(import_graph()))
    assert not cycles, "import cycles:\n" + "\n".join(" <-> ".join(c) for c in cycles)


def test_cycles_named_by_the_issue_are_open():
    graph = import_graph()
    assert "mreg.cli" not in graph["mreg.registration.register_cli"]
    assert "mreg.sim.capture" not in graph["mreg.sim.colour_process"]
    assert "mreg.sim.anatomy" not in graph["mreg.sim.femur_shape"]
    assert "mreg.sim.capture" not in graph["mreg.sim.motion_effects"]
    assert not any("mreg.cli" in targets for m, targets in graph.items() if m not in ("mreg.__main__",))
