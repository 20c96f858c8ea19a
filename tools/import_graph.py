"""Print the import graph between the package's top-level folders and fail on a cycle.

Every ``import``/``from ... import`` counts, at module level and inside functions alike, because a lazy import
is still a dependency. Usage: ``python tools/import_graph.py`` (exit 1 and the cycle printed if there is one).
"""

import ast
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
FOLDERS = ("core", "models", "runtime", "overlays", "compile", "quantize", "evaluation", "superpoint_dpu")
PACKAGE = "superpoint_dpu"


def folder_of(module: str):
    """The top-level folder an absolute module name is in, or None for a module outside the package."""
    parts = module.split(".")
    if parts[0] != PACKAGE:
        return None
    return parts[1] if len(parts) > 1 and parts[1] in FOLDERS else PACKAGE


def imports(path: Path, dotted: str):
    tree = ast.parse(path.read_text(), str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield folder_of(alias.name)
        elif isinstance(node, ast.ImportFrom):
            base = dotted.rsplit(".", node.level)[0] if node.level else ""
            name = f"{base}.{node.module}" if node.level and node.module else (node.module or base)
            if node.level and not node.module:
                for alias in node.names:
                    yield folder_of(f"{base}.{alias.name}")
            else:
                yield folder_of(name)


def graph():
    edges = {f: set() for f in FOLDERS}
    for folder in FOLDERS:
        for path in sorted((ROOT / folder).rglob("*.py")):
            rel = path.relative_to(ROOT / folder).with_suffix("")
            parts = [p for p in rel.parts if p != "__init__"]
            prefix = PACKAGE if folder == PACKAGE else f"{PACKAGE}.{folder}"
            dotted = ".".join([prefix, *parts]) if parts else prefix
            if path.name == "__init__.py":
                dotted += ".__init__"
            for target in imports(path, dotted):
                if target and target != folder:
                    edges[folder].add(target)
    return edges


def find_cycle(edges):
    state, stack = {}, []

    def visit(node):
        state[node] = 1
        stack.append(node)
        for nxt in sorted(edges[node]):
            if state.get(nxt) == 1:
                return stack[stack.index(nxt) :] + [nxt]
            if nxt not in state:
                found = visit(nxt)
                if found:
                    return found
        stack.pop()
        state[node] = 2
        return None

    for node in FOLDERS:
        if node not in state:
            found = visit(node)
            if found:
                return found
    return None


def main() -> int:
    edges = graph()
    for folder in FOLDERS:
        print(f"{folder:15s} -> {', '.join(sorted(edges[folder])) or '(nothing)'}")
    cycle = find_cycle(edges)
    if cycle:
        print("cycle: " + " -> ".join(cycle))
        return 1
    print("no cycle")
    return 0


if __name__ == "__main__":
    sys.exit(main())
