#!/usr/bin/env python3
"""The crate's module import graph: cycles (strongly connected components of
more than one file) and, given a layer order, imports that run upwards.

    python3 scripts/import_graph.py            # report; exit 1 on a cycle or an upward import
    python3 scripts/import_graph.py --dot      # the graph in Graphviz dot

A file imports a module when it names `crate::a::b…` (in a `use` or a path);
`crate::a::b::Item` resolves to the longest prefix that is a file of the tree
(`src/a/b.rs`, `src/a/b/mod.rs`, then `src/a.rs`, `src/a/mod.rs`).
"""
import os
import re
import sys

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "src")

# Lowest first: a module may import from its own layer or below.
LAYERS = [
    ["yaml", "digest", "files", "frames", "vehicle", "valhalla"],
    ["features", "dynamics", "driver", "output"],
    ["stages", "sources", "services"],
    ["config", "resources", "pipeline", "training"],
    ["report", "lib", "main", "train_cmd", "calibrate"],
]


def module_files():
    mods = {}
    for dirpath, _, files in os.walk(ROOT):
        for f in files:
            if not f.endswith(".rs"):
                continue
            path = os.path.relpath(os.path.join(dirpath, f), ROOT)
            parts = path[:-3].split(os.sep)
            if parts[-1] == "mod":
                parts = parts[:-1]
            mods["::".join(parts)] = path
    return mods


def resolve(path, mods):
    parts = path.split("::")
    for n in range(len(parts), 0, -1):
        m = "::".join(parts[:n])
        if m in mods:
            return m
    return None


def edges(mods):
    out = {m: set() for m in mods}
    pat = re.compile(r"crate((?:::[A-Za-z_][A-Za-z0-9_]*)+)")
    group = re.compile(r"crate::([A-Za-z_][A-Za-z0-9_:]*)::\{([^}]*)\}")
    for m, path in mods.items():
        text = open(os.path.join(ROOT, path), encoding="utf-8").read()
        text = re.sub(r"(?s)#\[cfg\(test\)\]\s*mod tests.*", "", text)  # unit tests may import anything
        targets = [x[2:] for x in pat.findall(text)]
        for base, items in group.findall(text):
            targets += [base + "::" + i.strip().split(" ")[0].split("::")[0] for i in items.split(",") if i.strip()]
        for t in targets:
            r = resolve(t, mods)
            if r and r != m and not m.startswith(r + "::") and not r.startswith(m + "::"):
                out[m].add(r)
        # `use child::…` / `use super::…` inside the module tree.
        for name in re.findall(r"(?m)^\s*(?:pub(?:\([a-z]+\))?\s+)?use\s+(super(?:::super)*|[a-z_][a-z0-9_]*)::([A-Za-z_][A-Za-z0-9_:]*)", text):
            head, rest = name
            parent = m.rsplit("::", 1)[0] if "::" in m else ""
            if head.startswith("super"):
                base = m
                for _ in head.split("::"):
                    base = base.rsplit("::", 1)[0] if "::" in base else ""
                t = (base + "::" if base else "") + rest
            elif (m + "::" + head) in mods:
                t = m + "::" + head + "::" + rest
            else:
                continue
            r = resolve(t, mods)
            if r and r != m and not m.startswith(r + "::") and not r.startswith(m + "::"):
                out[m].add(r)
    return out


def sccs(g):
    index, low, stack, on, res = {}, {}, [], set(), []
    counter = [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in g[v]:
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
            res.append(comp)

    sys.setrecursionlimit(10000)
    for v in g:
        if v not in index:
            visit(v)
    return [c for c in res if len(c) > 1]


def layer(m):
    top = m.split("::")[0]
    for i, names in enumerate(LAYERS):
        if top in names:
            return i
    return None


def main():
    mods = module_files()
    g = edges(mods)
    if "--dot" in sys.argv:
        print("digraph imports {")
        for a in sorted(g):
            for b in sorted(g[a]):
                print(f'  "{a}" -> "{b}";')
        print("}")
        return 0
    cycles = sccs(g)
    print(f"{len(mods)} modules, {sum(len(v) for v in g.values())} imports")
    for c in sorted(cycles, key=len, reverse=True):
        print(f"cycle of {len(c)} files: {', '.join(sorted(c))}")
    # The same between top-level modules (a directory with its files is one):
    # a parent file naming its children's types is not a cycle, a package
    # that imports a package that imports it back is.
    top = lambda m: m.split("::")[0]
    pg = {}
    for a in g:
        pg.setdefault(top(a), set()).update(top(b) for b in g[a] if top(b) != top(a))
    pcycles = sccs(pg)
    for c in sorted(pcycles, key=len, reverse=True):
        print(f"cycle of {len(c)} modules: {', '.join(sorted(c))}")
    cycles += pcycles
    up = [(a, b) for a in g for b in g[a] if layer(a) is not None and layer(b) is not None and layer(b) > layer(a)]
    for a, b in sorted(up):
        print(f"upward: {a} -> {b}")
    # A new top-level module must be given a layer, or its imports go unchecked.
    unplaced = sorted({m.split("::")[0] for m in g if layer(m) is None})
    for m in unplaced:
        print(f"no layer: {m} (add it to LAYERS in {os.path.basename(__file__)})")
    print(f"{len(cycles)} cycle(s), {len(up)} upward import(s)")
    return 1 if cycles or up or unplaced else 0


if __name__ == "__main__":
    sys.exit(main())
