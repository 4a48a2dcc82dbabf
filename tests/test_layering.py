"""Layers only import downward (dm_control style): torch-free stages and mujoco-free planners.

Importing a module is not enough to see its layer: an import inside a function body runs only
when that function is called (motion/path.py once reached torch that way). So the subprocess also
executes every import statement found anywhere in the module's source (and, for a package, in its
submodules' sources), function bodies included, before it looks for the banned module.
"""
import importlib.util
import os
import subprocess
import sys

import pytest

_BANNED = [
    ("arm_idp.world", "torch"),  # scene, C-space, image, expert, rollout
    ("arm_idp.datafile", "torch"),  # the HDF5 file
    ("arm_idp.nets", "mujoco"), ("arm_idp.nets", "h5py"),  # networks, losses, metrics
    ("arm_idp.nets.planners", "fcl"),  # (the kinematic mapper reads world.cspace's cell grid)
    ("arm_idp.motion", "torch"),
    ("arm_idp.figures", "mujoco"), ("arm_idp.palette", "numpy"),
]

# Submodules whose function-level imports go up a layer on purpose, and why.
_LAZY_UP = {
    # executed success over a dataset split reads the torch-backed ArmDataset and, for a trained
    # policy, arm_idp.runs; replaying one plan (path, execution, video) stays torch-free
    "arm_idp.motion.evaluation": "evaluate_executed",
}

# Runs in the subprocess: import the module, then every module any of its sources imports.
_PROBE = '''
import ast, importlib, pkgutil, sys
module, banned, skip = sys.argv[1], sys.argv[2], set(sys.argv[3:])
mod = importlib.import_module(module)
names = [module]
if hasattr(mod, "__path__"):
    names += [m.name for m in pkgutil.walk_packages(mod.__path__, module + ".")]
for name in names:
    if name in skip:
        continue
    spec = importlib.util.find_spec(name)
    tree = ast.parse(open(spec.origin, encoding="utf-8").read())
    for node in ast.walk(tree):
        targets = []
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            targets = [node.module] + [f"{node.module}.{alias.name}" for alias in node.names]
        for target in targets:
            try:
                importlib.import_module(target)
            except ImportError:  # `from x import name` of a non-module name
                pass
sys.exit(banned in sys.modules)
'''


@pytest.mark.parametrize("module, banned", _BANNED)
def test_module_does_not_import(module, banned):
    if importlib.util.find_spec(module) is None:
        pytest.fail(f"{module} does not exist")
    code = f"import sys, {module}; sys.exit({banned!r} in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0, f"{module} imports {banned}"
    probe = subprocess.run([sys.executable, "-c", _PROBE, module, banned, *_LAZY_UP])
    assert probe.returncode == 0, f"a function-level import in {module} reaches {banned}"


def test_probe_sees_a_lazy_import(tmp_path):
    """A module that imports its banned module only inside a function passes the plain import
    check and fails the probe (the hole the probe closes)."""
    (tmp_path / "banned_mod.py").write_text("")
    (tmp_path / "lazy_mod.py").write_text("def f():\n    import banned_mod\n")
    env = {**os.environ, "PYTHONPATH": str(tmp_path)}
    plain = "import sys, lazy_mod; sys.exit('banned_mod' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", plain], env=env).returncode == 0
    probe = subprocess.run([sys.executable, "-c", _PROBE, "lazy_mod", "banned_mod"], env=env)
    assert probe.returncode == 1


# The CLIs users type: flags -> config -> library. A library module that imported one would
# drive a command line from inside (experiments once drove train's parser by monkey-patching).
_CLIS = ("arm_idp.gen", "arm_idp.train", "arm_idp.evaluate", "arm_idp.replay",
         "arm_idp.experiments", "arm_idp.bench")


def test_nothing_imports_a_cli():
    """No module of the package imports a CLI module, function bodies included (bench's
    subcommand modules are one CLI and import each other's helpers only within bench/)."""
    import ast
    from pathlib import Path

    root = Path(__file__).parents[1] / "arm_idp"
    found = []
    for path in sorted(root.rglob("*.py")):
        module = ".".join(path.relative_to(root.parent).with_suffix("").parts)
        module = module.removesuffix(".__init__")
        for node in ast.walk(ast.parse(path.read_text())):
            targets = []
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                targets = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
            for target in targets:
                cli = next((c for c in _CLIS if target == c or target.startswith(c + ".")), None)
                if cli and not (cli == "arm_idp.bench" and module.startswith("arm_idp.bench")):
                    found.append(f"{module} imports {target}")
    assert not found, found
