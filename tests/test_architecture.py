"""The package's layers: imports run one way, with no cycle, and cheap modules stay cheap.

Layers, bottom to top (a module may import its own layer and the ones below):

    errors, io, interrupts  <  compute  <  risk  <  envs  <  rl  <  evaluation  <  training
        <  experiments, agent, sb3  <  cli

Imports of rewardrisk modules sit at the top of a module; only the `cli` package imports a
command's layer inside the command, so that `rewardrisk --help` and `measure`
start without loading the training stack.
"""

import ast
import functools
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "src" / "rewardrisk"
LAYERS = {
    "errors": 0,
    "io": 0,
    "interrupts": 0,
    "compute": 1,
    "risk": 2,
    "envs": 3,
    "rl": 4,
    "evaluation": 5,
    "training": 6,
    "experiments": 7,
    "agent": 7,
    "sb3": 7,
    "cli": 8,
    "__main__": 9,
    "__init__": 9,
}


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def layer(module: str) -> int:
    parts = module.split(".")
    return LAYERS[parts[1] if len(parts) > 1 else "__init__"]


def imports(path: Path):
    """(imported rewardrisk module, line, at module level?) for every import in the file."""
    tree = ast.parse(path.read_text())
    top = {id(node) for node in tree.body}
    for node in tree.body:  # `if TYPE_CHECKING:` imports: for annotations, never run
        if isinstance(node, ast.If) and getattr(node.test, "id", None) == "TYPE_CHECKING":
            top |= {id(n) for n in node.body}
    package = module_name(path) if path.name == "__init__.py" else module_name(path).rpartition(".")[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(
                    package.split(".")[: len(package.split(".")) - node.level + 1] + ([base] if base else [])
                )
            # `from package import module` imports the module; `from module import name`, the module
            names = [n for n in (f"{base}.{a.name}" for a in node.names) if _is_module(n)] or [base]
        else:
            continue
        for name in names:
            if name.startswith("rewardrisk") and _is_module(name):
                yield name, node.lineno, id(node) in top


def _is_module(name: str) -> bool:
    path = PACKAGE.parent / Path(*name.split("."))
    return path.with_suffix(".py").exists() or (path / "__init__.py").exists()


@functools.cache
def graph():
    edges = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        edges[module_name(path)] = list(imports(path))
    return edges


def test_every_module_belongs_to_a_layer():
    unplaced = [m for m in graph() if (m.split(".")[1] if "." in m else "__init__") not in LAYERS]
    assert not unplaced, unplaced
    assert len([m for m in graph() if m.count(".") == 1]) <= 14, "the top level shows the layers, not modules"


def test_imports_never_run_up_the_layers():
    wrong = [
        f"{m} -> {target} (line {line})"
        for m, targets in graph().items()
        for target, line, _ in targets
        if target != "rewardrisk" and layer(target) > layer(m)
    ]
    assert not wrong, "\n".join(wrong)


def test_no_import_cycles():
    modules = graph()
    edges = {m: {t for t, _, _ in targets if t in modules and t != m} for m, targets in modules.items()}
    # a package imports its own modules (re-exports); its modules importing the package back is the cycle to catch
    state, path = {}, []

    def visit(node):
        state[node] = "open"
        path.append(node)
        for nxt in sorted(edges.get(node, ())):
            if nxt.startswith(node + "."):
                continue
            if state.get(nxt) == "open":
                raise AssertionError("import cycle: " + " -> ".join(path[path.index(nxt) :] + [nxt]))
            if nxt not in state:
                visit(nxt)
        path.pop()
        state[node] = "done"

    for module in sorted(edges):
        if module not in state:
            visit(module)


def test_internal_imports_sit_at_the_top_of_modules():
    # the exceptions: the CLI imports each command's layer inside the command; the package's
    # `__getattr__` imports `rewardrisk.Agent` (JAX, gymnasium) only when asked for
    lazy = {"rewardrisk": "rewardrisk.agent"}
    inside = [
        f"{m}: {target} (line {line})"
        for m, targets in graph().items()
        if m != "rewardrisk.cli" and not m.startswith("rewardrisk.cli.")
        for target, line, at_top in targets
        if not at_top and m not in lazy or (m in lazy and lazy[m] != target and not at_top)
    ]
    assert not inside, "\n".join(inside)


# the modules that implement a rollout path (and the envs, which are built by type)
ROLLOUT_IMPLEMENTATIONS = {
    "rewardrisk.rl.rollout",
    "rewardrisk.rl.host_rollout",
    "rewardrisk.training.engines",
    "rewardrisk.evaluation.episodes",
    "rewardrisk.evaluation.host",
}
PATH_TYPES = {"HostEnv", "FunctionalEnv", "HostRollout", "ScanRollout", "ObsNorm", "EnvCarry"}


def path_branches(path: Path):
    """(line, what) for each place that tells the rollout paths apart by name or type."""
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Attribute) and node.attr in ("host", "is_host"):
            yield node.lineno, f".{node.attr}"
        elif isinstance(node, ast.Call) and isinstance(node.func, ast.Name):
            args = node.args
            if node.func.id == "getattr" and len(args) > 1 and getattr(args[1], "value", None) == "host":
                yield node.lineno, 'getattr(..., "host")'
            elif node.func.id in ("isinstance", "issubclass") and len(args) > 1:
                names = {n.id for n in ast.walk(args[1]) if isinstance(n, ast.Name)}
                names |= {n.attr for n in ast.walk(args[1]) if isinstance(n, ast.Attribute)}
                if names & PATH_TYPES:
                    yield node.lineno, f"{node.func.id}(..., {', '.join(sorted(names & PATH_TYPES))})"


def test_only_the_rollout_implementations_tell_the_paths_apart():
    """Above the rollouts, code programs against `envs.Env` and `rl.Rollout`: no branch on
    whether an env is a gymnasium (host) env, by attribute, name or type."""
    found = [
        f"{module_name(path)}:{line}: {what}"
        for path in sorted(PACKAGE.rglob("*.py"))
        if module_name(path) not in ROLLOUT_IMPLEMENTATIONS and not module_name(path).startswith("rewardrisk.envs")
        for line, what in path_branches(path)
    ]
    assert not found, "\n".join(found)


def test_the_branch_check_sees_a_branch(tmp_path):
    bad = tmp_path / "bad.py"
    bad.write_text("if trainer.host or isinstance(env, HostEnv) or getattr(env, 'host', False):\n    pass\n")
    assert [what for _, what in path_branches(bad)] == [".host", "isinstance(..., HostEnv)", 'getattr(..., "host")']


@pytest.mark.parametrize(
    "module, forbidden",
    [
        ("rewardrisk.risk.measures", ("gymnasium", "scipy", "rewardrisk.envs", "optax")),
        ("rewardrisk.risk", ("gymnasium", "rewardrisk.envs", "rewardrisk.rl")),
        ("rewardrisk", ("gymnasium", "rewardrisk.envs", "matplotlib")),
    ],
)
def test_importing_the_measures_loads_no_environment(module, forbidden):
    code = f"import sys, {module}; print(' '.join(sorted(sys.modules)))"
    loaded = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert not [
        m for m in loaded if m.split(".")[0] in forbidden or any(m.startswith(f + ".") or m == f for f in forbidden)
    ]


def test_every_cited_section_of_the_math_exists():
    """Code, tests and docs cite `docs/math.md §n` (or §n.m); each section must be there."""
    headings = set(re.findall(r"^#{2,3} (\d+(?:\.\d+)?)[. ]", (ROOT / "docs" / "math.md").read_text(), flags=re.M))
    cited = {}
    files = [
        *PACKAGE.rglob("*.py"),
        *(ROOT / "tests").glob("*.py"),
        *(ROOT / "docs").glob("*.md"),
        ROOT / "README.md",
        *(ROOT / "benchmarks").glob("*.py"),
        *(ROOT / "experiments").rglob("*.py"),
        *(ROOT / "scripts").glob("*.py"),
        *PACKAGE.rglob("*.toml"),
    ]
    for path in files:
        text = path.read_text()
        for section in re.findall(r"math\.md §(\d+(?:\.\d+)?)", text) + (
            re.findall(r"(?<![\w/])§(\d+(?:\.\d+)?)", text) if path.name == "math.md" else []
        ):
            cited.setdefault(section, path)
    assert len(cited) >= 6
    missing = {s: str(p.relative_to(ROOT)) for s, p in cited.items() if s not in headings}
    assert not missing, missing


def test_nothing_points_outside_the_repository():
    """A clone has neither the notes beside the repository nor its tracker: nothing refers to them."""
    files = [
        p
        for p in ROOT.rglob("*")
        if p.is_file()
        and p.suffix in (".py", ".md", ".toml", ".txt", ".cfg")
        and not any(
            part in (".venv", "mutants", "results", ".git", ".pytest_cache", ".hypothesis", "build")
            or part.endswith(".egg-info")
            for part in p.relative_to(ROOT).parts
        )
    ]
    bad = []
    for path in files:
        for i, line in enumerate(path.read_text().splitlines(), 1):
            if re.search(r"\.\./shared|SPEC\.md|\bSPEC \d|\bissue #?\d|\bissues? \d", line):
                bad.append(f"{path.relative_to(ROOT)}:{i}: {line.strip()[:80]}")
    assert not bad, "\n".join(bad)


def test_every_env_column_has_its_display_entry():
    """The store, the report and the CLI show an env's columns from `evaluation.columns` alone:
    a column an env declares without an entry there would be dropped from every table."""
    from rewardrisk.envs import ENVS, HostEnv
    from rewardrisk.envs.trading import TradingEnv
    from rewardrisk.evaluation.columns import COLUMNS, known

    for env_type in (*ENVS.values(), HostEnv, TradingEnv):
        missing = [c for c in env_type.evaluation_columns if c not in COLUMNS]
        assert not missing, f"{env_type.__name__}: {missing}"
    assert [c.name for c in known(["bad_rate", "mean_action", "run"])] == ["mean_action", "bad_rate"]
