"""The layers and their import directions: ems <- envs <- agents <- experiments.training <- entry points.

Two checks: each layer imported in a fresh interpreter (with every one of its modules) loads nothing from a
layer above it; and a static reading of every import statement, those inside functions included, finds
no import upwards and no import circle between modules. Plus the size rule: no source file over 400 lines
outside the tests.
"""

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("ems", "envs", "agents", "experiments")
MAX_LINES = 400


def layer(module: str) -> int:
    """0 ems, 1 envs, 2 agents, 3 the training layer, 4 the entry points (the rest of experiments)."""
    top = module.split(".")[0]
    if top == "experiments":
        return 3 if module == "experiments.training" or module.startswith("experiments.training.") else 4
    return PACKAGES.index(top)


def project_modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in (ROOT / pkg).rglob("*.py"):
            rel = path.relative_to(ROOT).with_suffix("")
            parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
            out[".".join(parts)] = path
    return out


def imports_of(path: Path, module: str, known: set[str]) -> set[str]:
    """Project modules that ``path`` imports anywhere in its body (resolved to the longest known name)."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found = set()

    def add(name: str) -> None:
        while name and name not in known:
            name = name.rpartition(".")[0]
        if name and name != module:
            found.add(name)

    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                add(alias.name)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            for alias in node.names:  # `from pkg import module` imports the module
                full = f"{base}.{alias.name}"
                add(full if full in known else base)
    return found


GRAPH_MODULES = project_modules()
GRAPH = {m: imports_of(p, m, set(GRAPH_MODULES)) for m, p in GRAPH_MODULES.items()}


def test_no_import_points_up_a_layer():
    wrong = sorted(f"{m} -> {t}" for m, targets in GRAPH.items() for t in targets
                   if layer(t) > layer(m) and not (t == "experiments" and m.startswith("experiments")))
    assert not wrong, "imports up a layer:\n" + "\n".join(wrong)


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []
    counter = [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    sys.setrecursionlimit(max(sys.getrecursionlimit(), 10_000))
    for v in graph:
        if v not in index:
            visit(v)
    return out


def test_no_import_circle_between_modules():
    # a package's __init__ importing its own submodules is not a circle of ideas: leave those edges out
    graph = {m: {t for t in ts if not m.startswith(t + ".")} for m, ts in GRAPH.items()}
    assert not _cycles(graph), f"import circles: {_cycles(graph)}"


def test_the_checker_sees_a_circle_and_an_upward_import():
    # the two checks above can fail: a made-up graph with both faults
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert layer("ems.physics") < layer("envs.core") < layer("agents.dqn") < layer("experiments.training.loop") \
        < layer("experiments.cli")


@pytest.mark.parametrize("package", ["ems", "envs", "agents", "experiments.training"])
def test_a_fresh_interpreter_importing_a_layer_loads_nothing_above_it(package):
    code = (
        "import importlib, json, pkgutil, sys\n"
        f"pkg = importlib.import_module({package!r})\n"
        "for info in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + '.'):\n"
        "    importlib.import_module(info.name)\n"
        "print(json.dumps(sorted(m for m in sys.modules if m.split('.')[0] in "
        f"{list(PACKAGES)!r})))\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert done.returncode == 0, done.stderr
    loaded = json.loads(done.stdout.strip().splitlines()[-1])
    above = [m for m in loaded if layer(m) > layer(package) and m != "experiments"]
    assert not above, f"importing {package} loaded {above}"


def test_no_source_file_is_over_400_lines():
    long = []
    for folder in (*PACKAGES, "benchmarks", "notebooks"):
        for path in (ROOT / folder).rglob("*"):
            if path.suffix in (".py", ".c", ".h") and "__pycache__" not in path.parts:
                n = len(path.read_text(encoding="utf-8").splitlines())
                if n > MAX_LINES:
                    long.append(f"{path.relative_to(ROOT)}: {n}")
    assert not long, "files over 400 lines: " + ", ".join(long)


def test_experiments_holds_wings_not_loose_modules():
    # experiments/ is its wings (cli, sweeps, paper, analysis, export, speed) and the training layer: a module
    # beside its __init__ (a config.py, trainer.py or io.py above all) belongs in one of them
    loose = sorted(p.name for p in (ROOT / "experiments").glob("*.py") if p.name != "__init__.py")
    assert not loose, f"modules directly under experiments/: {loose}"
