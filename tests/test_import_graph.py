"""The package's import graph goes one way (docs/architecture.md): each part imports only those below it.

Read from the source with ``ast`` (imports inside functions included), so a lazy import cannot hide an
edge: the policy at the bottom (its reactive runtime inside it), data and the sim beside it, online,
rollout, scripts and experiments composing them; compat imports LeRobot only. No module imports itself
back, however far round.
"""

import ast
import sys
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "lerobot_lift"

# Part -> the parts it may import (besides itself). "keys", "wrench_state", "force_stats" and "threads" are
# modules, the others are subpackages. The thread rule is for entry points: the policy (built in every
# LeRobot process that trains or runs a LIFT) and compat do not import it.
ALLOWED: dict[str, set[str]] = {
    "keys": set(),
    "wrench_state": {"keys"},
    "force_stats": {"keys"},
    "threads": set(),
    "compat": set(),
    "policy": {"compat", "keys", "wrench_state", "force_stats"},
    "data": {"compat", "keys", "force_stats", "threads"},
    "sim": {"keys", "wrench_state", "threads"},
    "online": {"compat", "keys", "policy", "data", "sim", "threads"},
    "rollout": {"compat", "keys", "wrench_state", "policy", "data", "sim", "online", "threads"},
    "scripts": {"compat", "keys", "wrench_state", "policy", "data", "sim", "online", "rollout", "threads"},
    "experiments": {
        "compat",
        "keys",
        "wrench_state",
        "policy",
        "data",
        "sim",
        "online",
        "rollout",
        "scripts",
        "threads",
    },
}


def _modules() -> dict[str, Path]:
    out = {}
    for path in PACKAGE.rglob("*.py"):
        parts = ("lerobot_lift", *path.relative_to(PACKAGE).with_suffix("").parts)
        out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return out


MODULES = _modules()


def _imports(module: str, path: Path) -> set[str]:
    """The ``lerobot_lift`` modules ``module`` imports (a name imported from a package: that submodule)."""
    package = module if path.name == "__init__.py" else module.rsplit(".", 1)[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, *([node.module] if node.module else [])])
            names = [f"{base}.{a.name}" if f"{base}.{a.name}" in MODULES else base for a in node.names]
        else:
            continue
        for name in names:
            while name and name not in MODULES:
                name = name.rpartition(".")[0]
            if name.startswith("lerobot_lift") and name != module:
                found.add(name)
    return found


GRAPH = {module: _imports(module, path) for module, path in MODULES.items()}


def _part(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "<root>"


def test_every_part_is_known():
    assert {_part(m) for m in MODULES} - {"<root>"} == set(ALLOWED)


def test_each_part_imports_only_the_parts_below_it():
    wrong = sorted(
        f"{module} imports {target}"
        for module, targets in GRAPH.items()
        for target in targets
        if _part(module) != "<root>"
        and _part(target) != _part(module)
        and _part(target) not in ALLOWED[_part(module)]
    )
    assert wrong == []


def test_nothing_imports_the_package_root():
    # The root registers the policy and env types for LeRobot; parts import the modules they use.
    assert sorted(m for m, targets in GRAPH.items() if "lerobot_lift" in targets) == []


def test_no_import_cycle():
    cycles, state = [], dict.fromkeys(GRAPH, 0)  # 0 unseen, 1 on the path, 2 done

    def visit(module: str, path: list[str]) -> None:
        state[module] = 1
        for target in sorted(GRAPH[module]):
            if state[target] == 1:
                cycles.append([*path[path.index(target) :], target])
            elif state[target] == 0:
                visit(target, [*path, target])
        state[module] = 2

    for module in sorted(GRAPH):
        if state[module] == 0:
            visit(module, [module])
    assert cycles == []


def test_compat_imports_lerobot_only():
    third_party = set()
    for module, path in MODULES.items():
        if _part(module) != "compat":
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and not node.level:
                third_party.add(node.module.split(".")[0])
            elif isinstance(node, ast.Import):
                third_party.update(alias.name.split(".")[0] for alias in node.names)
    assert third_party - set(sys.stdlib_module_names) <= {"lerobot", "lerobot_lift"}


def _drawn_edges() -> set[tuple[str, str]]:
    """The arrows of docs/architecture.md's diagram (``a --> b & c``)."""
    text = (PACKAGE.parent / "docs" / "architecture.md").read_text()
    diagram = text.split("```mermaid", 1)[1].split("```", 1)[0]
    edges = set()
    for line in diagram.splitlines():
        if "-->" in line:
            source, targets = line.split("-->")
            edges |= {(source.strip(), t.strip()) for t in targets.split("&")}
    return edges


def test_the_architecture_diagram_draws_the_imports_the_code_has():
    code = {
        (_part(module), _part(target))
        for module, targets in GRAPH.items()
        for target in targets
        if _part(module) not in ("<root>", _part(target))
    }
    drawn = _drawn_edges()
    reach = {part: {b for a, b in drawn if a == part} for part in ALLOWED}
    for _ in ALLOWED:  # the transitive closure of the drawn arrows
        reach = {part: below | {c for b in below for c in reach[b]} for part, below in reach.items()}
    assert sorted(drawn - code) == []  # an arrow the code does not have
    assert sorted((a, b) for a, b in code if b not in reach[a]) == []  # an import the diagram misses
