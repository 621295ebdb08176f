"""The README's commands after the plain install, in a fresh virtual environment (issue 15).

A new virtual environment gets ``pip install <this repository>`` with no extras, then runs every
command the README documents (the set-up line, the command-line table, the dataset section, the
``eco-jax ...`` mentions, the Python snippets) at small sizes. Each must exit 0 or, where it needs
an extra, exit non-zero with one line on stderr that names an extra of ``pyproject.toml`` and no
traceback (a Python snippet: an ImportError naming the extra). Every module of the package must
import, or fail only for want of a package that an extra provides.

The commands run two at a time (they are compile-bound; CI's machine has two cores).
"""

import ast
import concurrent.futures
import json
import os
import re
import resource
import shlex
import shutil
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest

from . import helpers

ROOT = helpers.ROOT
README = (ROOT / "README.md").read_text()
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
EXTRAS = set(PYPROJECT["project"].get("optional-dependencies", {}))
SAMPLE = ROOT / "eco_jax" / "data" / "sample"
LOG = "nuscenes_scene-0061.npz"  # in the bundled sample and in the shared logs
INSTALL_TIMEOUT = 900  # s: pip resolves and installs jax, pyarrow, ... (cached: about a minute)
COMMAND_TIMEOUT = 600  # s per command
EXTRA_NAMED = re.compile(r"(?:eco-jax|\.)\[([\w-]+)\]")  # 'eco-jax[notebooks]', '.[alpasim]'

# The smallest run of each documented command; {work}, {log}, {one}, {two} are filled in.
# Only the commands the README mentions run, and every one it mentions needs an entry here.
RECIPES = {
    "demo": ["eco-jax demo --samples 1"],
    "convert": [  # the case: .npz output needs no pyarrow
        "eco-jax convert plans.npz {log} --samples 2",
        "eco-jax refine plans.npz out",
    ],
    "refine": None,  # with convert, and in the dataset section
    "merge": [  # two shards of one input, joined
        "eco-jax convert shards.npz {log} --samples 2",
        "eco-jax refine shards.npz s0 --shard 0/2",
        "eco-jax refine shards.npz s1 --shard 1/2",
        "eco-jax merge s0 s1 --into merged",
    ],
    "sweep": ["eco-jax sweep --max-windows 2 --samples 1 --ws 3 --wc 8 --wd 0.05"],
    "study samples": ["eco-jax study samples --max-windows 2 --samples 2"],
    "study boundary": ["eco-jax study boundary --max-windows 2 --samples 1"],
    "study operators": ["eco-jax study operators --max-windows 2 --samples 1"],
    "study law": ["eco-jax study law --max-windows 2 --samples 1"],
    "study envelope": ["eco-jax study envelope --quick --max-windows 2"],
    "closed-loop": [  # without and with ECO; --burden runs the table, then the burden replay
        "eco-jax closed-loop --logs {one} --seeds 1 --profiles default --steps 2 --variants "
        "raw,paper --burden --samples 1"
    ],
    "tune": ["eco-jax tune --logs {two} --steps 1 --grid 1"],
    "train-policy": [  # one training scene (the bundled sample's are held out)
        "eco-jax train-policy --logs {logdir} --pattern nuscenes_scene-0553.npz --preset "
        "mlp_small --steps 2 --out p.npz"
    ],
    "figures": ["eco-jax figures figures --quick"],
    "serve": ["eco-jax serve alpasim --upstream localhost:6790 --port 6789"],
}
# a command that needs an extra exits non-zero in the plain install, naming it
NEEDS_EXTRA = {"figures": "notebooks", "serve": "alpasim"}
# the names a Python snippet uses without defining them
SNIPPET_PREAMBLE = """\
import jax
import numpy as np
from eco_jax import emulate, windows_from_log
from eco_jax.data import io
_log = io.load_sample()[0]
_w = windows_from_log(_log.times, _log.ego_pose, K=2, N=6, dt=0.5, stride=2.0)
history, history_mask = np.asarray(_w.history), np.asarray(_w.history_mask)
plans = np.asarray(emulate.emulate_batch(jax.random.key(0), np.asarray(_w.future), 1, dt=0.5))
plans = plans[:, 0]
plan = plans[0, :, :2]
"""
# a snippet that uses none of the preamble's names runs without it: it may be one that must come
# before the process's first jax computation (``runtime.set_small_loop_bytes``)
PREAMBLE_NAMES = ("jax", "np", "emulate", "windows_from_log", "io", "history", "history_mask")
PREAMBLE_NAMES += ("plans", "plan", "_log", "_w")


def _code(snippet: str) -> str:
    """A snippet without its comments."""
    return "\n".join(line.split("#", 1)[0] for line in snippet.splitlines())


def snippet_program(snippet: str) -> str:
    """The program a README snippet runs as: the preamble and the snippet, or the snippet alone
    when its code (comments aside) names nothing the preamble defines."""
    code = _code(snippet)
    uses = any(re.search(rf"\b{re.escape(n)}\b", code) for n in PREAMBLE_NAMES)
    return SNIPPET_PREAMBLE + snippet if uses else snippet


IMPORT_ALL = """\
import importlib, json, pkgutil, eco_jax
failed = {}
for m in pkgutil.walk_packages(eco_jax.__path__, "eco_jax."):
    try:
        importlib.import_module(m.name)
    except Exception as e:
        failed[m.name] = [type(e).__name__, str(e), getattr(e, "name", None)]
print(json.dumps(failed))
"""


def documented_commands() -> set[str]:
    """The eco-jax commands the README names (``study X`` per study), from code and blocks."""
    spans = re.findall(r"`(eco-jax [^`]+)`", README)
    blocks = re.findall(r"```bash\n(.*?)```", README, re.S)
    lines = [ln.split("&&")[-1].strip() for b in blocks for ln in b.splitlines()]
    found = set()
    for text in spans + [ln for ln in lines if ln.startswith("eco-jax ")]:
        m = re.match(r"eco-jax ([a-z][a-z-]*)(?: \{([a-z,]+)\}| ([a-z]+))?", text)
        if not m:
            continue  # eco-jax COMMAND --help
        if m.group(1) == "study":
            found |= {f"study {s}" for s in (m.group(2) or m.group(3) or "").split(",") if s}
        else:
            found.add(m.group(1))
    return found


def dataset_section() -> list[str]:
    """The README's "Refining a recorded dataset" commands, made small: one log, 2 samples."""
    section = README.split("### Refining a recorded dataset", 1)[1]
    block = re.search(r"```bash\n(.*?)```", section, re.S).group(1)
    out = []
    for line in block.strip().splitlines():
        words = ["{log}" if w.endswith("*.npz") else w for w in shlex.split(line, comments=True)]
        if "--samples" in words:
            words[words.index("--samples") + 1] = "2"
        out.append(" ".join(words))
    assert len(out) == 2 and out[0].startswith("eco-jax convert"), out
    return out


def _extra_requirement_names() -> set[str]:
    names = set()
    for reqs in PYPROJECT["project"].get("optional-dependencies", {}).values():
        for r in reqs:
            names.add(re.match(r"[A-Za-z0-9_.-]+", r).group(0).lower().replace("-", "_"))
    return names


def test_readme_names_only_extras_that_exist():
    named = {x for group in EXTRA_NAMED.findall(README) for x in group.split(",")}
    named |= {x for g in re.findall(r"\.\[([\w,-]+)\]", README) for x in g.split(",")}
    assert named and named <= EXTRAS, named - EXTRAS


def test_every_documented_command_has_a_recipe():
    missing = documented_commands() - set(RECIPES)
    assert not missing, f"README commands with no recipe in this test: {sorted(missing)}"


def test_a_process_start_snippet_runs_without_the_preamble():
    """The README's ``set_small_loop_bytes`` lines must come before any jax computation, so they
    run alone; a snippet that uses the preamble's plans keeps it."""
    snippets = re.findall(r"```python\n(.*?)```", README, re.S)
    start = [s for s in snippets if "set_small_loop_bytes" in s]
    assert start and all(snippet_program(s) == s for s in start)
    uses_plans = [s for s in snippets if re.search(r"\bplans\b", _code(s))]
    assert uses_plans and all(snippet_program(s).startswith(SNIPPET_PREAMBLE) for s in uses_plans)


def test_library_code_does_not_import_scipy():
    """scipy is the tests' independent reference (house rule), not a dependency of eco_jax."""
    found = []
    for path in sorted((ROOT / "eco_jax").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0:
                names = [node.module or ""]
            else:
                continue
            if any(n.split(".")[0] == "scipy" for n in names):
                found.append(f"{path.relative_to(ROOT)}:{node.lineno}")
    assert not found, found


@pytest.fixture(scope="module")
def fresh(tmp_path_factory):
    """A fresh venv with the plain install of a copy of this repository.

    Returns:
        (the venv's bin directory, a work directory, the environment, the recipe fields).
    """
    base = tmp_path_factory.mktemp("fresh")
    env_dir = base / "venv"
    made = subprocess.run(
        [sys.executable, "-m", "venv", str(env_dir)], capture_output=True, text=True
    )
    python = env_dir / ("Scripts" if os.name == "nt" else "bin") / "python"
    if made.returncode != 0 or not python.exists():
        pytest.skip(f"cannot create a virtual environment here: {made.stderr.strip()[-300:]}")
    src = base / "src"  # a copy, so that the build leaves nothing in the working tree
    src.mkdir()
    for name in ("pyproject.toml", "README.md", "LICENSE", "MANIFEST.in", "setup.cfg"):
        if (ROOT / name).exists():
            shutil.copy2(ROOT / name, src / name)
    shutil.copytree(
        ROOT / "eco_jax", src / "eco_jax", ignore=shutil.ignore_patterns("__pycache__", "*.pyc")
    )
    env = _env(python.parent)
    pip = [str(python), "-m", "pip", "install", "--quiet", "--disable-pip-version-check"]
    t0 = time.perf_counter()
    done = subprocess.run(
        pip + [str(src)], capture_output=True, text=True, env=env, timeout=INSTALL_TIMEOUT
    )
    assert done.returncode == 0, f"pip install failed:\n{done.stdout[-3000:]}{done.stderr[-3000:]}"
    print(f"\nplain install into a fresh venv: {time.perf_counter() - t0:.0f} s")
    work = base / "work"
    work.mkdir()
    logs = helpers.SHARED_LOGS if (helpers.SHARED_LOGS / LOG).exists() else SAMPLE
    for sub, names in (("one", [LOG]), ("two", [LOG, "nuscenes_scene-0103.npz"])):
        (work / sub).mkdir()
        for n in names:
            shutil.copy2(SAMPLE / n, work / sub / n)
    fill = {"log": str(logs / LOG), "one": "one", "two": "two", "logdir": str(logs)}
    return python.parent, work, env, fill


def _env(bin_dir: Path) -> dict:
    """The fresh venv's environment: cold, as on a new machine.

    Not the test run's shared compilation cache (``JAX_COMPILATION_CACHE_*`` from conftest), but
    the CLI's own, in a directory that starts empty, as ``~/.cache/eco_jax/xla`` does for a new
    user: the first command that compiles a program stores it, the later ones load it. The CLI
    bounds that cache, so jax locks it (``filelock`` is a dependency), and the two commands that
    run at once here share it safely. XLA compiles as in the rest of the suite (conftest's
    ``--xla-opt``, passed on by ``JAX_DISABLE_MOST_OPTIMIZATIONS`` and ``XLA_FLAGS``); the
    commands as a user gets them run in tests/test_commands.py.
    """
    drop = ("PYTHONPATH", "VIRTUAL_ENV", "ECO_JAX_TEST_XLA_CACHE")
    env = {
        k: v
        for k, v in os.environ.items()
        if k not in drop and not k.startswith(("JAX_COMPILATION_CACHE", "JAX_PERSISTENT_CACHE"))
    }
    env.update(
        PATH=f"{bin_dir}{os.pathsep}{env.get('PATH', '')}",
        VIRTUAL_ENV=str(bin_dir.parent),
        PYTHONNOUSERSITE="1",
        ECO_JAX_CACHE=str(bin_dir.parent.parent / "eco-jax-cache"),
        MPLBACKEND="Agg",
    )
    return env


def _children_cpu() -> float:
    use = resource.getrusage(resource.RUSAGE_CHILDREN)
    return use.ru_utime + use.ru_stime


def _run(argv: list[str], work: Path, env: dict) -> dict:
    t0 = time.perf_counter()
    try:
        p = subprocess.run(
            argv, cwd=work, env=env, capture_output=True, text=True, timeout=COMMAND_TIMEOUT
        )
        rc, out, err = p.returncode, p.stdout, p.stderr
    except subprocess.TimeoutExpired as e:
        rc, out, err = "timeout", str(e.stdout or ""), str(e.stderr or "")
    return {"rc": rc, "out": out, "err": err, "s": time.perf_counter() - t0}


def _check_command(res: dict, extra: str | None) -> str | None:
    """Why `res` breaks the rule, or None when it keeps it."""
    err_lines = [ln for ln in res["err"].splitlines() if ln.strip()]
    if extra is None:
        if res["rc"] != 0 or "Traceback" in res["err"]:
            return f"exit {res['rc']}"
        return None
    if res["rc"] == 0:
        return f"exit 0, but it needs the {extra!r} extra in a plain install"
    if "Traceback" in res["err"] or len(err_lines) != 1:
        return f"exit {res['rc']} with {len(err_lines)} stderr lines (wanted one, no traceback)"
    named = EXTRA_NAMED.findall(err_lines[0])
    if extra not in named or not set(named) <= EXTRAS:
        return f"its message names {named}, not the {extra!r} extra of pyproject.toml"
    return None


def _check_snippet(res: dict) -> str | None:
    """Why a snippet's run breaks the rule (exit 0, or an ImportError naming an extra)."""
    if res["rc"] == 0:
        return None
    errors = re.findall(r"^(\w+Error): (.*)$", res["err"], re.M)
    if errors and errors[-1][0] in ("ImportError", "ModuleNotFoundError"):  # the one raised
        named = EXTRA_NAMED.findall(errors[-1][1])
        if named and set(named) <= EXTRAS:
            return None  # needs an extra, and says which
    return f"exit {res['rc']}: {': '.join(errors[-1]) if errors else res['err'][-300:]}"


def _dirname(label: str) -> str:
    return re.sub(r"\W+", "_", label).strip("_")


def _jobs(fill: dict) -> list[tuple[str, list[str], str | None]]:
    """(label, command lines run in order, the extra it needs or None), longest first."""
    documented = documented_commands()
    jobs = []
    for name, lines in RECIPES.items():
        if lines is not None and name in documented:
            jobs.append((name, [ln.format(**fill) for ln in lines], NEEDS_EXTRA.get(name)))
    jobs.append(("dataset section", [ln.format(**fill) for ln in dataset_section()], None))
    helps = ["eco-jax --help"] + [
        f"eco-jax {c.split()[0]} --help" for c in sorted(documented) if not c.startswith("study ")
    ]
    jobs.append(("--help", sorted(set(helps)) + ["eco-jax study --help"], None))
    order = ["tune", "closed-loop", "study operators", "study law", "demo"]
    return sorted(jobs, key=lambda j: order.index(j[0]) if j[0] in order else len(order))


@pytest.mark.slow
def test_documented_commands_after_a_plain_install(fresh):
    bin_dir, work, env, fill = fresh
    python = str(bin_dir / "python")
    snippets = re.findall(r"```python\n(.*?)```", README, re.S)
    assert snippets, "the README's Python snippets"

    def job(label, lines, extra):
        results = []
        for line in lines:
            res = _run(shlex.split(line), work / _dirname(label), env)
            results.append((line, res, _check_command(res, extra)))
            if results[-1][2]:
                break  # a later line (refine) needs the earlier one's output
        return results

    for label, _, _ in _jobs(fill):
        (work / _dirname(label)).mkdir(exist_ok=True)
        for sub in ("one", "two"):
            link = work / _dirname(label) / sub
            if not link.exists():
                link.symlink_to(work / sub, target_is_directory=True)
    (work / "python").mkdir()
    t0, cpu0 = time.perf_counter(), _children_cpu()
    with concurrent.futures.ThreadPoolExecutor(max_workers=min(2, os.cpu_count() or 1)) as pool:
        futures = [pool.submit(job, *j) for j in _jobs(fill)]
        imports = pool.submit(_run, [python, "-c", IMPORT_ALL], work / "python", env)
        snippet_runs = [
            pool.submit(_run, [python, "-c", snippet_program(s)], work / "python", env)
            for s in snippets
        ]
        results = [r for f in futures for r in f.result()]
        results += [
            (f"python snippet {i + 1}", f.result(), _check_snippet(f.result()))
            for i, f in enumerate(snippet_runs)
        ]
    wall, cpu = time.perf_counter() - t0, _children_cpu() - cpu0
    print(f"\nfresh-install commands: {wall:.0f} s wall, {cpu:.0f} s CPU")
    for line, res, why in results:
        first = (res["out"].strip().splitlines() or res["err"].strip().splitlines() or [""])[0]
        last = (res["err"].strip().splitlines() or res["out"].strip().splitlines() or [""])[-1]
        print(f"  [{res['rc']}] {res['s']:5.1f} s  {line[:90]}\n      {first[:110]}")
        if last != first:
            print(f"      ... {last[:110]}")
    problems = [
        f"{line}: {why}\n--- stdout\n{res['out'][-1500:]}\n--- stderr\n{res['err'][-3000:]}"
        for line, res, why in results
        if why
    ]
    res = imports.result()
    assert res["rc"] == 0, res["err"][-3000:]
    allowed = _extra_requirement_names()
    for module, (kind, message, missing) in json.loads(res["out"]).items():
        top = (missing or "").split(".")[0].lower()
        named = set(EXTRA_NAMED.findall(message))
        ok = kind in ("ImportError", "ModuleNotFoundError") and (
            (named and named <= EXTRAS) or top in allowed
        )
        if not ok:
            problems.append(f"import {module}: {kind}: {message}")
    assert not problems, "\n\n".join(problems)
