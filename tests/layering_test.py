"""The layers of the tree, checked on its sources.

- The clients (client/) and the code both sides share (common/) include no
  header of the server (server/): a client links the client library and
  common/, never a target of server/CMakeLists.txt.
- The Python package (client/python/src/metaadapt) has no import cycle,
  counting imports inside functions too (Client and Recorder stand on
  _transport, not on each other).

usage: /usr/bin/python3 tests/layering_test.py REPO
"""
import ast
import os
import re
import sys

INCLUDE = re.compile(r'^\s*#\s*include\s+"(server/[^"]+)"', re.M)


def python_imports(package_dir):
    """{module: {modules of the package it imports}}, e.g. "metaadapt.client"."""
    root = os.path.dirname(package_dir)
    modules = {}
    for folder, _, files in os.walk(package_dir):
        for name in files:
            if not name.endswith(".py"):
                continue
            path = os.path.join(folder, name)
            parts = os.path.relpath(path, root)[:-3].split(os.sep)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            modules[".".join(parts)] = path
    graph = {}
    for module, path in modules.items():
        with open(path) as f:
            tree = ast.parse(f.read(), path)
        edges = set()
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                edges.update(a.name for a in node.names if a.name in modules)
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                for a in node.names:
                    sub = f"{node.module}.{a.name}"
                    if sub in modules:
                        edges.add(sub)
                    elif node.module in modules and not a.name.startswith("_") \
                            and not a.name.endswith(("_pb2", "_pb2_grpc")):
                        # A name the package defines (its __init__ runs). A
                        # private name or a *_pb2 is a module the build makes
                        # (the extension, generated messages), not a cycle.
                        edges.add(node.module)
        edges.discard(module)
        graph[module] = edges
    return graph


def find_cycle(graph):
    """One cycle as a list of modules, or None."""
    state = {}

    def visit(node, path):
        state[node] = "open"
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == "open":
                return path[path.index(nxt):] + [nxt]
            if nxt not in state:
                found = visit(nxt, path + [nxt])
                if found:
                    return found
        state[node] = "done"
        return None

    for start in sorted(graph):
        if start not in state:
            found = visit(start, [start])
            if found:
                return found
    return None


def main():
    repo = sys.argv[1]
    package = os.path.join(repo, "client", "python", "src", "metaadapt")
    cycle = find_cycle(python_imports(package))
    if cycle:
        sys.exit("layering: the Python package has an import cycle: " + " -> ".join(cycle))
    print("layering: the Python package has no import cycle")
    bad = []
    for top in ("client", "common"):
        for root, _, files in os.walk(os.path.join(repo, top)):
            for name in files:
                if not name.endswith((".h", ".cc")):
                    continue
                path = os.path.join(root, name)
                with open(path, errors="replace") as f:
                    for m in INCLUDE.finditer(f.read()):
                        bad.append(f"{os.path.relpath(path, repo)}: includes {m.group(1)}")
    if bad:
        sys.exit("layering: the clients and common/ must not include the server's headers:\n  " + "\n  ".join(bad))
    print("layering: client/ and common/ include nothing of server/")


if __name__ == "__main__":
    main()
