"""The README's Python examples: every name they import exists, and the env example runs.

The library examples use placeholders (``full_cloud``, ``demo_points``) and full-size
runs, so they are checked for their imports; the Gymnasium example is complete and
small, so it runs as written.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"


def _blocks() -> list[str]:
    return re.findall(r"^```python\n(.*?)^```", README.read_text(), flags=re.S | re.M)


def test_readme_has_an_example_for_each_package() -> None:
    blocks = _blocks()
    imported = set()
    for block in blocks:
        for node in ast.walk(ast.parse(block)):
            if isinstance(node, ast.ImportFrom):
                imported.add(node.module.split(".")[0])
            elif isinstance(node, ast.Import):
                imported.update(alias.name.split(".")[0] for alias in node.names)
    assert {"envs", "sst_torch", "gymnasium"} <= imported


@pytest.mark.parametrize("index", range(len(_blocks())))
def test_readme_example_imports_resolve(index: int) -> None:
    tree = ast.parse(_blocks()[index])
    imports = [node for node in tree.body if isinstance(node, (ast.Import, ast.ImportFrom))]
    assert imports, f"README block {index} imports nothing"
    namespace: dict[str, object] = {}
    # each import statement on its own, so a failure names the one that broke
    for node in imports:
        code = ast.unparse(node)
        try:
            exec(compile(code, f"README block {index}", "exec"), namespace)
        except ImportError as exc:
            pytest.fail(f"README block {index}: `{code}` fails: {exc}")


def test_readme_env_example_runs_as_written() -> None:
    (block,) = [b for b in _blocks() if 'gym.make("sst/Pour-v1"' in b]
    namespace: dict[str, object] = {}
    exec(compile(block, "README env example", "exec"), namespace)
    info, reward = namespace["info"], namespace["reward"]
    assert {"cost", "landed", "spilled", "in_cup"} <= set(info)
    assert reward == pytest.approx(-info["cost"])
    assert 0.0 <= info["cost"] <= 1.0
    namespace["env"].close()


def _has(owner: object, attr: str) -> bool:
    """``owner.attr`` exists: an attribute, a property, or a declared (dataclass) field."""
    if hasattr(owner, attr):
        return True
    return isinstance(owner, type) and any(attr in getattr(k, "__annotations__", {}) for k in owner.__mro__)


@pytest.mark.parametrize("index", range(len(_blocks())))
def test_readme_example_attributes_exist(index: int) -> None:
    """Every ``Name.attr`` on an imported name, or on a variable made by one, exists.

    A variable assigned from ``Cls(...)`` or ``Cls.fit(...)``/``Cls.load(...)`` stands
    for an instance of that class, and one assigned from a function's call for an
    instance of the function's return annotation, where that is a class.
    """
    import inspect
    import typing

    tree = ast.parse(_blocks()[index])
    namespace: dict[str, object] = {}
    for node in tree.body:
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            exec(compile(ast.unparse(node), "README", "exec"), namespace)
    known: dict[str, object] = {k: v for k, v in namespace.items() if not k.startswith("__")}

    def owner_of(call: ast.expr) -> object | None:
        if not isinstance(call, ast.Call):
            return None
        func = call.func
        if isinstance(func, ast.Name) and func.id in known:
            target = known[func.id]
        elif isinstance(func, ast.Attribute) and isinstance(func.value, ast.Name) and func.value.id in known:
            if isinstance(known[func.value.id], type) and func.attr in ("fit", "load"):
                return known[func.value.id]
            target = getattr(known[func.value.id], func.attr, None)
        else:
            return None
        if isinstance(target, type):
            return target
        hint = typing.get_type_hints(target).get("return") if inspect.isfunction(target) else None
        return hint if isinstance(hint, type) else None

    checked = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Assign) and len(node.targets) == 1 and isinstance(node.targets[0], ast.Name):
            owner = owner_of(node.value)
            if owner is not None:
                known[node.targets[0].id] = owner
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in known:
            owner = known[node.value.id]
            assert _has(owner, node.attr), f"README block {index}: `{node.value.id}.{node.attr}` does not exist on {owner!r}"
            checked.append(f"{node.value.id}.{node.attr}")
    assert checked, f"README block {index}: no attribute was checked"


def test_readme_commands_use_existing_scripts_and_options(run_script) -> None:
    """Every ``scripts/<name>.py --option`` in the README, in ``results/*.md`` and in the
    scripts' own usage lines names a script and options it has."""
    root = README.parent
    uses: dict[str, set[str]] = {}
    for doc in (README, *sorted((root / "results").glob("*.md")), *sorted((root / "scripts").glob("*.py"))):
        # a command runs to the end of its code span or line (wrapped commands: the first line)
        for name, rest in re.findall(r"scripts/(\w+)\.py([^`\n]*)", doc.read_text()):
            uses.setdefault(name, set()).update(re.findall(r"(?<![\w-])--[a-z][a-z0-9-]*", rest))
    assert len(uses) >= 10, sorted(uses)
    for name, options in sorted(uses.items()):
        script = root / "scripts" / f"{name}.py"
        assert script.is_file(), f"the README runs scripts/{name}.py, which does not exist"
        if not options:
            continue
        proc = run_script(name, "--help")
        assert proc.returncode == 0, proc.stderr[-2000:]
        offered = set(re.findall(r"(?<![\w-])--[a-z][a-z0-9-]*", proc.stdout))
        missing = sorted(options - offered)
        assert not missing, f"the README passes {missing} to scripts/{name}.py, which offers {sorted(offered)}"


def test_readme_and_results_links_point_at_files() -> None:
    """Every relative Markdown link of the README and of ``results/*.md`` names a file that exists."""
    root = README.parent
    docs = [README, *sorted((root / "results").glob("*.md"))]
    links = 0
    for doc in docs:
        for target in re.findall(r"\]\(([^)\s]+)\)", doc.read_text()):
            if re.match(r"[a-z]+:", target) or target.startswith("#"):
                continue  # a URL or an anchor
            links += 1
            path = (doc.parent / target.split("#")[0]).resolve()
            assert path.exists(), f"{doc.relative_to(root)} links to {target}, which does not exist"
    assert links >= 2  # (the README links results/cost_model.md)
