"""The import-rule checker behind ``tests/test_dependency_rule.py``: the allowed-imports table of docs/design.md
against every ``import`` statement of the project's packages (module level and deferred), with ``ast``.

:func:`check` returns one line per violation; the tests assert the list is empty on the real tree, and that it is
not when a forbidden edge, a cycle or a private name is planted in a copy of the tree.
"""

from __future__ import annotations

import ast
import pathlib
import re

PACKAGES = ("infra", "logtools", "sitl", "companion")


def read_table(design_md: str) -> dict[str, tuple[str, ...]]:
    """The ```` ```imports ```` block of the design doc as {row: allowed prefixes}."""
    m = re.search(r"```imports\n(.*?)```", design_md, re.S)
    if m is None:
        raise ValueError("docs/design.md has no ```imports block")
    table: dict[str, tuple[str, ...]] = {}
    for raw in m.group(1).splitlines():
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        key, sep, rest = line.partition(":")
        if not sep:
            raise ValueError(f"bad row in the imports table: {raw!r}")
        key = key.strip()
        if key in table:
            raise ValueError(f"row {key} given twice in the imports table")
        allowed = tuple(a.strip() for a in rest.split(",") if a.strip() and a.strip() != "-")
        table[key] = allowed
    return table


def modules(root: pathlib.Path) -> dict[str, pathlib.Path]:
    """Module name -> file for every .py file of the packages (a package's own file is ``pkg.__init__``)."""
    out = {}
    for pkg in PACKAGES:
        for p in sorted((root / pkg).rglob("*.py")):
            out[".".join(p.relative_to(root).with_suffix("").parts)] = p
    return out


def _under(mod: str, prefix: str) -> bool:
    return mod == prefix or mod.startswith(prefix + ".")


def row_of(mod: str, table) -> str | None:
    """The longest row key that ``mod`` falls under (``X.__init__`` also falls under ``X``)."""
    best = None
    for key in table:
        if _under(mod, key) and (best is None or len(key) > len(best)):
            best = key
    return best


def _resolve(name: str, mods) -> str | None:
    """A dotted name as the project module it denotes: itself, or its package's ``__init__``."""
    if name in mods:
        return name
    if name + ".__init__" in mods:
        return name + ".__init__"
    return None


def edges(mod: str, path: pathlib.Path, mods):
    """(target module, line, imported names, module aliases) for each import of the project in ``path``."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    pkg_parts = mod.split(".")[:-1]          # the package a module (or an __init__) is in
    out = []
    aliases: dict[str, str] = {}             # local name -> project module it is bound to
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name.split(".")[0] not in PACKAGES:
                    continue
                target = _resolve(a.name, mods)
                if target is None:
                    out.append((None, node.lineno, a.name, ()))
                    continue
                out.append((target, node.lineno, None, ()))
                if a.asname:
                    aliases[a.asname] = target
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg_parts[:len(pkg_parts) - (node.level - 1)]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            if name.split(".")[0] not in PACKAGES:
                continue
            plain = []
            for a in node.names:
                sub = _resolve(f"{name}.{a.name}", mods)
                if sub is not None:   # a submodule imported by name
                    out.append((sub, node.lineno, None, ()))
                    aliases[a.asname or a.name] = sub
                else:
                    plain.append(a.name)
            if plain:
                target = _resolve(name, mods)
                out.append((target, node.lineno, name if target is None else None, tuple(plain)))
    private_uses = []
    for node in ast.walk(tree):
        if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in aliases
                and node.attr.startswith("_") and not node.attr.startswith("__")):
            private_uses.append((aliases[node.value.id], node.lineno, node.attr))
    return out, private_uses


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan, iterative)."""
    index, low, on, stack, result = {}, {}, set(), [], []
    counter = [0]
    for start in sorted(graph):
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = counter[0]
        counter[0] += 1
        stack.append(start)
        on.add(start)
        while work:
            v, it = work[-1]
            for w in it:
                if w not in index:
                    index[w] = low[w] = counter[0]
                    counter[0] += 1
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(sorted(graph.get(w, ())))))
                    break
                if w in on:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = []
                    while True:
                        w = stack.pop()
                        on.discard(w)
                        comp.append(w)
                        if w == v:
                            break
                    if len(comp) > 1:
                        result.append(sorted(comp))
    return result


def check(root: pathlib.Path, table: dict[str, tuple[str, ...]]) -> list[str]:
    """Every violation of the rules of docs/design.md in the tree at ``root``, one line each."""
    mods = modules(root)
    problems = []
    graph: dict[str, set[str]] = {m: set() for m in mods}
    for mod, path in mods.items():
        row = row_of(mod, table)
        rel = path.relative_to(root)
        if row is None:
            problems.append(f"{rel}: module {mod} has no row in the imports table of docs/design.md")
        found, private_uses = edges(mod, path, mods)
        for target, line, missing, names in found:
            if target is None:
                problems.append(f"{rel}:{line}: imports {missing}, which is not a module of the project")
                continue
            if target != mod:
                graph[mod].add(target)
            if row is not None and target != mod:
                allowed = _under(target, row) or any(_under(target, a) for a in table[row])
                if not allowed:
                    problems.append(f"{rel}:{line}: {mod} imports {target}, not allowed by row '{row}'")
            for n in names:
                if n.startswith("_") and not n.startswith("__") and target != mod:
                    problems.append(f"{rel}:{line}: {mod} imports the private name {n} of {target}")
        for target, line, attr in private_uses:
            if target != mod:
                problems.append(f"{rel}:{line}: {mod} uses the private name {attr} of {target}")
    for comp in _cycles(graph):
        problems.append("import cycle: " + " -> ".join(comp))
    return problems
