"""The two layers stay apart: the library (``torchrl_edas`` outside ``experiments/``) needs
torch, torchrl, tensordict, tqdm and numpy only; the lab (``torchrl_edas.experiments``, the
examples) and its extras (dm-control, mujoco, gymnasium, matplotlib, tyro) are never needed
by it. The fast checks read the source and import it with the lab's packages blocked; the
slow one builds the release artefacts (sdist and wheel), installs the wheel alone into a fresh
virtualenv and runs its tests there, and reloads a policy that the lab trained."""

from __future__ import annotations

import ast
import json
import os
import re
import shutil
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

import torchrl_edas

ROOT = Path(__file__).resolve().parents[2]
TESTS = Path(__file__).resolve().parent
PACKAGE = Path(torchrl_edas.__file__).resolve().parent  # the imported copy, wherever it is
LAB = PACKAGE / "experiments"
PACKAGE_SOURCE = ROOT / "torchrl_edas"  # what the slow test installs: this checkout's package

# What the library may never import: the lab, the example and benchmark scripts, and the
# lab's extras (plus ray, which nothing here needs).
FORBIDDEN = (
    "torchrl_edas.experiments",
    "examples",
    "benchmarks",
    "dm_control",
    "mujoco",
    "gymnasium",
    "matplotlib",
    "tyro",
    "ray",
)
DEPENDENCIES = {"torch", "torchrl", "tensordict", "tqdm", "numpy"}
LAB_EXTRAS = {"dm-control", "mujoco", "gymnasium", "matplotlib", "tyro"}

# The library's tests and their helpers are the files of tests/library/ (the lab's are in
# tests/lab/): they import no lab at module level, and the slow test runs them where the lab
# is not installed.
LIBRARY_TESTS = tuple(sorted(p.name for p in TESTS.glob("*.py")))


def _forbidden(module: str) -> bool:
    return any(module == f or module.startswith(f + ".") for f in FORBIDDEN)


def _imports(tree: ast.AST, package: str) -> list[tuple[int, str, bool]]:
    """Every module ``tree`` imports, as ``(line, module, inside a function)``.

    ``package`` is the package the source lives in, to resolve relative imports; ``from a
    import b`` yields ``a`` and ``a.b`` (``b`` may be a submodule); ``importlib.import_module``
    and ``__import__`` with a literal name count too.
    """
    found = []

    def visit(node: ast.AST, in_function: bool) -> None:
        if isinstance(node, ast.Import):
            found.extend((node.lineno, a.name, in_function) for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                parent = ".".join(parts[: len(parts) - node.level + 1])
                base = f"{parent}.{base}" if base else parent
            found.append((node.lineno, base, in_function))
            found.extend((node.lineno, f"{base}.{a.name}", in_function) for a in node.names)
        elif (
            isinstance(node, ast.Call)
            and (
                (isinstance(node.func, ast.Name) and node.func.id == "__import__")
                or (isinstance(node.func, ast.Attribute) and node.func.attr == "import_module")
            )
            and node.args
            and isinstance(node.args[0], ast.Constant)
            and isinstance(node.args[0].value, str)
        ):
            found.append((node.lineno, node.args[0].value, in_function))
        inner = in_function or isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
        for child in ast.iter_child_nodes(node):
            visit(child, inner)

    visit(tree, False)
    return found


def _library_files() -> list[Path]:
    files = sorted(p for p in PACKAGE.rglob("*.py") if LAB not in p.parents)
    assert len(files) > 5, f"no library sources under {PACKAGE}"
    return files


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _package_of(path: Path) -> str:
    name = _module_name(path)
    return name if path.name == "__init__.py" else name.rpartition(".")[0]


def _violations(path: Path, *, module_level_only: bool = False, package: str = "") -> list[str]:
    """One message per line of ``path`` that imports a forbidden module."""
    tree = ast.parse(path.read_text(), filename=str(path))
    bad = {}
    for line, module, in_function in _imports(tree, package):
        if _forbidden(module) and not (module_level_only and in_function):
            bad.setdefault(line, f"{path}:{line} imports {module}")
    return [bad[line] for line in sorted(bad)]


def test_the_import_check_sees_every_kind_of_import(tmp_path):
    """The static check is not vacuous: top-level, in-function, relative and dynamic imports
    of the lab are all caught, with their line."""
    source = tmp_path / "probe.py"
    source.write_text(
        textwrap.dedent(
            """\
            import torch
            from matplotlib import pyplot
            def f():
                import dm_control.suite
                from ..experiments import tasks
                from .. import experiments
                return importlib.import_module("tyro")
            from torchrl_edas.data import flatten
            """
        )
    )
    found = _violations(source, package="torchrl_edas.objectives")
    assert [int(v.split(":")[1].split()[0]) for v in found] == [2, 4, 5, 6, 7], found
    assert found[2].endswith(":5 imports torchrl_edas.experiments"), found  # relative, resolved
    assert _violations(source, module_level_only=True, package="torchrl_edas") == [
        f"{source}:2 imports matplotlib"
    ]


def test_the_library_never_imports_the_lab_or_its_extras():
    """(Static) no module of the library imports the lab, the examples or the lab's extras,
    at the top or inside a function."""
    bad = [v for p in _library_files() for v in _violations(p, package=_package_of(p))]
    assert not bad, "the library imports what it must not:\n" + "\n".join(bad)


def test_library_tests_do_not_import_the_lab_at_module_level():
    """The library's tests run where the lab is not installed (see the slow test below); a
    test that needs the lab imports it inside itself, after ``pytest.importorskip``."""
    assert "test_layers.py" in LIBRARY_TESTS, f"no library tests found in {TESTS}"
    bad = [v for name in LIBRARY_TESTS for v in _violations(TESTS / name, module_level_only=True)]
    assert not bad, "library tests import the lab at module level:\n" + "\n".join(bad)


_IMPORT_BLOCKED = """
import importlib, json, sys, traceback
blocked, modules = json.loads(sys.argv[1]), json.loads(sys.argv[2])
for name in blocked:
    sys.modules[name] = None  # any import of it (or of its submodules) raises ImportError
failures = {}
for name in ["torchrl_edas", *modules]:
    try:
        module = importlib.import_module(name)
        for attr in getattr(module, "__all__", []):
            getattr(module, attr)
    except Exception:
        failures[name] = traceback.format_exc(limit=-3)
loaded = sorted(m for m in sys.modules if sys.modules[m] is not None
                and any(m == b or m.startswith(b + ".") for b in blocked))
print(json.dumps({"failures": failures, "loaded": loaded}))
"""


def test_every_library_module_imports_with_the_lab_blocked():
    """(Dynamic) in a fresh interpreter where the lab and its extras cannot be imported,
    ``torchrl_edas`` and every module of the library import, and every name of each
    ``__all__`` resolves."""
    modules = sorted({_module_name(p) for p in _library_files()} - {"torchrl_edas"})
    assert "torchrl_edas.objectives.crr" in modules and "torchrl_edas.networks" in modules
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    out = subprocess.run(
        [sys.executable, "-c", _IMPORT_BLOCKED, json.dumps(FORBIDDEN), json.dumps(modules)],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=PACKAGE.parent,
        env=env,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert not result["failures"], "\n".join(
        f"{name}:\n{tb}" for name, tb in result["failures"].items()
    )
    assert not result["loaded"], result["loaded"]
    assert set(torchrl_edas.__all__) >= {"EquivariantAugment", "TranslationBounds", "CRRLoss"}


def _requirement_name(requirement: str) -> str:
    name = re.match(r"\s*([A-Za-z0-9][A-Za-z0-9._-]*)", requirement).group(1)
    return re.sub(r"[-_.]+", "-", name).lower()  # PEP 503


def test_pyproject_dependencies_are_the_library_stack():
    """``[project] dependencies`` are exactly torch, torchrl, tensordict, tqdm and numpy;
    the lab's packages are the ``[examples]`` extra."""
    tomllib = pytest.importorskip("tomllib")  # Python 3.11+
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    names = [_requirement_name(r) for r in project["dependencies"]]
    assert len(names) == len(set(names)), names
    assert set(names) == DEPENDENCIES, project["dependencies"]
    extras = {_requirement_name(r) for r in project["optional-dependencies"]["examples"]}
    assert extras >= LAB_EXTRAS, project["optional-dependencies"]["examples"]


# What installs from an index (PyPI): right only once the package is published there.
_INDEX_INSTALL = re.compile(r"pip install\s+[\"']?torchrl_edas\b")


def test_every_install_line_from_the_index_says_it_waits_for_publication():
    """The package is on no index yet: every ``pip install torchrl_edas`` of the README and
    the docs says, on its line, that it is for once the package is published (the lines that
    work today install from a checkout or a built wheel)."""
    pages = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
    if not (ROOT / "docs").is_dir():
        pytest.skip("no docs beside the tests (the library's suite run on its own)")
    bad = [
        f"{page.relative_to(ROOT)}:{n}: {line.strip()}"
        for page in pages
        for n, line in enumerate(page.read_text().splitlines(), 1)
        if _INDEX_INSTALL.search(line) and "published" not in line
    ]
    assert not bad, "install lines that need the package on an index:\n" + "\n".join(bad)


def test_the_version_has_one_source():
    """pyproject.toml reads the version from ``torchrl_edas.__version__`` (no second copy)."""
    tomllib = pytest.importorskip("tomllib")  # Python 3.11+
    pyproject = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert "version" not in pyproject["project"], pyproject["project"].get("version")
    assert "version" in pyproject["project"]["dynamic"]
    dynamic = pyproject["tool"]["setuptools"]["dynamic"]["version"]
    assert dynamic == {"attr": "torchrl_edas.__version__"}, dynamic
    # A PEP 440 release (0.2.0), pre-release (0.3.0rc1) or development release (0.3.0.dev0).
    release = r"\d+\.\d+\.\d+((a|b|rc)\d+)?(\.dev\d+)?"
    assert re.fullmatch(release, torchrl_edas.__version__), torchrl_edas.__version__


# --- the library alone, in a fresh virtualenv -------------------------------------------------

_INI = """\
[pytest]
addopts = --strict-markers -m "not slow" -p no:cacheprovider
markers = slow: end-to-end checks (minutes); run with -m slow
testpaths = tests
"""


def _run(cmd: list, *, cwd: Path, env: dict, timeout: float) -> str:
    out = subprocess.run(
        [str(c) for c in cmd],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    text = out.stdout + out.stderr
    # pip warns once per ignored find-links location: noise, not information.
    text = "\n".join(line for line in text.splitlines() if "is ignored" not in line)
    command = " ".join(map(str, cmd))
    assert out.returncode == 0, f"{command} failed ({out.returncode}):\n{text[-6000:]}"
    return text


def _readme_usage() -> str:
    readme = (ROOT / "README.md").read_text()
    section = readme.split("\n## Usage\n", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```python\n(.*?)```", section, flags=re.S)
    assert len(blocks) == 1, f"README's Usage section holds {len(blocks)} python blocks"
    return blocks[0]


# Run in the fresh virtualenv: the policy that the lab's train_policy wrote, reloaded with the
# library alone (the lab is in the wheel, so it is blocked; its simulators are not installed).
_RELOAD = """
import json, sys
for name in ("torchrl_edas.experiments", "dm_control", "mujoco", "gymnasium", "ogbench"):
    sys.modules[name] = None
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl_edas import load_policy
policy = load_policy(sys.argv[1])
inputs = torch.load(sys.argv[2], weights_only=True)
with set_exploration_type(ExplorationType.DETERMINISTIC):
    action = policy(TensorDict(inputs, batch_size=[len(inputs["goal"])]))["action"]
print(json.dumps(action.tolist()))
"""


def _lab_checkpoint(folder: Path) -> tuple[Path, Path, list]:
    """A checkpoint written by the lab's ``train_policy`` (the test's own environment has the
    lab), the observations to act on and the trained policy's actions on them."""
    import torch
    from _synthetic import point_batch
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from torchrl_edas.experiments.training import TrainConfig, train_policy

    data = point_batch(128, 0, transitions=True)
    torch.manual_seed(0)
    run = train_policy(
        data, TrainConfig(steps=4, batch_size=16, num_cells=(16,)),
        in_keys=["position", "velocity", "goal"], goal_keys={"goal": "position"},
        checkpoint=folder / "run.pt", progress=False,
    )  # fmt: skip
    obs = data[:16].float()
    torch.save(obs.select("position", "velocity", "goal").to_dict(), folder / "obs.pt")
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        live = run.policy(obs)["action"].tolist()
    return folder / "run.pt", folder / "obs.pt", live


@pytest.mark.slow
def test_the_library_installs_and_passes_its_tests_without_the_lab(tmp_path):
    """The release artefacts build (``python -m build``: the sdist, then the wheel from it)
    and pass ``twine check --strict``; a fresh virtualenv with torch, torchrl and that wheel
    (``--no-deps``, so nothing the library does not declare sneaks in) plus tqdm, numpy,
    pytest and hypothesis: the lab's extras are absent, the installed version is
    ``torchrl_edas.__version__``, the README's usage block runs, a checkpoint the lab wrote
    reloads with the library alone and acts as the trained policy did, and the library's
    tests and doctests pass. Takes a few minutes (pip, then the tests on the CPU)."""
    times = {}
    start = last = time.perf_counter()

    def lap(name: str) -> None:  # shown with -s, also when a later stage fails
        nonlocal last
        now = time.perf_counter()
        times[name], last = round(now - last, 1), now
        print(f"\n[fresh venv] {name}: {times[name]} s", flush=True)

    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env["OMP_NUM_THREADS"] = "1"  # small models on a shared machine (the doctests too)
    venv = tmp_path / "venv"
    _run([sys.executable, "-m", "venv", venv], cwd=tmp_path, env=env, timeout=300)
    python = venv / "bin" / "python"
    pip = [python, "-m", "pip", "install", "--disable-pip-version-check"]
    _run([*pip, "torch==2.13.0", "torchrl==0.14.1"], cwd=tmp_path, env=env, timeout=1800)
    lap("torch + torchrl")
    # The artefacts are built from a copy of the checkout's sources, so that the build's
    # by-products (build/, *.egg-info) stay out of the working tree.
    src = tmp_path / "src"
    shutil.copytree(
        PACKAGE_SOURCE, src / "torchrl_edas", ignore=shutil.ignore_patterns("__pycache__")
    )
    for name in ("pyproject.toml", "README.md", "LICENSE"):
        if (ROOT / name).exists():
            shutil.copy(ROOT / name, src / name)
    dist = tmp_path / "dist"
    # build and twine come with the tests extra, in the environment running this test.
    _run([sys.executable, "-m", "build", "--outdir", dist, src], cwd=tmp_path, env=env,
         timeout=900)  # fmt: skip
    version = torchrl_edas.__version__
    wheel = dist / f"torchrl_edas-{version}-py3-none-any.whl"
    sdist = dist / f"torchrl_edas-{version}.tar.gz"
    assert wheel.is_file() and sdist.is_file(), sorted(p.name for p in dist.iterdir())
    _run([sys.executable, "-m", "twine", "check", "--strict", sdist, wheel], cwd=tmp_path,
         env=env, timeout=300)  # fmt: skip
    lap("sdist + wheel + twine check")
    _run([*pip, "--no-deps", wheel], cwd=tmp_path, env=env, timeout=900)
    _run([*pip, "tqdm", "numpy", "pytest", "hypothesis"], cwd=tmp_path, env=env, timeout=900)
    _run([python, "-m", "pip", "check"], cwd=tmp_path, env=env, timeout=300)
    lap("library wheel + test tools")

    probe = (
        "import importlib.util, json, sysconfig, torchrl_edas\n"
        "absent = ['dm_control', 'mujoco', 'matplotlib', 'gymnasium', 'tyro']\n"
        "from importlib.metadata import version\n"
        "print(json.dumps({'found': [m for m in absent if importlib.util.find_spec(m)],\n"
        "                  'package': torchrl_edas.__file__,\n"
        "                  'version': [torchrl_edas.__version__, version('torchrl_edas')],\n"
        "                  'purelib': sysconfig.get_paths()['purelib']}))\n"
    )
    printed = _run([python, "-c", probe], cwd=tmp_path, env=env, timeout=300)
    info = json.loads([line for line in printed.splitlines() if line.startswith("{")][-1])
    assert info["found"] == [], f"the lab's packages are importable in the venv: {info['found']}"
    purelib = Path(info["purelib"])
    assert Path(info["package"]).parent == purelib / "torchrl_edas", info
    assert info["version"] == [version, version], info

    usage = tmp_path / "usage.py"
    usage.write_text(_readme_usage())
    _run([python, usage], cwd=tmp_path, env=env, timeout=600)
    lap("README usage")

    checkpoint, obs, live = _lab_checkpoint(tmp_path)
    reload = tmp_path / "reload.py"
    reload.write_text(_RELOAD)
    printed = _run([python, reload, checkpoint, obs], cwd=tmp_path, env=env, timeout=600)
    assert json.loads(printed.strip().splitlines()[-1]) == live
    lap("lab's checkpoint reloaded")

    # The library's tests, copied next to a config of their own: the repo's pyproject
    # (doctests of the lab in addopts, testpaths) and its conftest do not apply here; the
    # conftest is copied for its thread setting, it imports nothing else.
    suite = tmp_path / "suite"
    # The same layout as here (tests/library/), so that paths relative to a test file hold.
    (suite / "tests" / "library").mkdir(parents=True)
    for name in LIBRARY_TESTS:
        shutil.copy(TESTS / name, suite / "tests" / "library" / name)
    shutil.copy(ROOT / "conftest.py", suite / "conftest.py")
    # Read by a test; as a config, pytest.ini takes precedence over it.
    shutil.copy(ROOT / "pyproject.toml", suite / "pyproject.toml")
    (suite / "pytest.ini").write_text(_INI)
    tests = _run([python, "-m", "pytest", "-q", "--durations=5"], cwd=suite, env=env, timeout=3000)
    lap("library tests")
    print(tests.strip().splitlines()[-1])
    assert re.search(r"\d+ passed", tests), tests[-3000:]

    doctests = _run(
        [
            python,
            "-m",
            "pytest",
            "-q",
            "-c",
            suite / "pytest.ini",
            "--rootdir",
            purelib,
            "--doctest-modules",
            purelib / "torchrl_edas",
            "--ignore",
            purelib / "torchrl_edas" / "experiments",
        ],
        cwd=tmp_path,
        env=env,
        timeout=1200,
    )
    lap("library doctests")
    assert re.search(r"\d+ passed", doctests), doctests[-3000:]
    print(doctests.strip().splitlines()[-1])
    times["total"] = round(time.perf_counter() - start, 1)
    print(f"[fresh venv] seconds per stage: {times}")
