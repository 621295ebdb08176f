"""Every documented ``eco-jax`` command at its default arguments, as a user runs it.

Each command runs as the installed program in a fresh process: the settings the program gives
itself for that command (``cli._own_process``), XLA's defaults otherwise (none of the suite's
compiler flags: the environment is cleaned of ``JAX_*`` / ``XLA_*`` / ``NPROC``), and one
persistent compilation cache shared by the commands, as a user's ``~/.cache/eco_jax/xla`` is.
Each runs under a watchdog: a command still running after ``WATCHDOG_S`` prints every thread's
Python stack (faulthandler) and fails (``eco-jax study operators`` used to hang; issue 31).
"""

import signal
import subprocess
import sys
import textwrap
import time

import pytest

from eco_jax import cli

from .helpers import SHARED_LOGS, user_env

pytestmark = [pytest.mark.slow, pytest.mark.users_config]

WATCHDOG_S = 420  # s: the slowest command at its defaults took about 100 s on 2 cores

# the program itself (console script eco-jax = eco_jax.cli:main), with faulthandler's timer
PROGRAM = textwrap.dedent(
    """
    import faulthandler, sys
    faulthandler.dump_traceback_later(float(sys.argv.pop(1)), exit=True)
    sys.argv[0] = "eco-jax"
    from eco_jax.cli import main
    sys.exit(main())
    """
)

# every command and study of the parser, with only what it requires
COMMANDS = {
    "demo": ["demo"],
    "convert": ["convert", "{tmp}/plans.npz"],
    "refine": ["refine", "{tmp}/plans.npz", "{tmp}/refined"],
    "merge": ["merge", "{tmp}/refined", "--into", "{tmp}/merged"],
    "sweep": ["sweep"],
    "study samples": ["study", "samples"],
    "study boundary": ["study", "boundary"],
    "study operators": ["study", "operators"],
    "study law": ["study", "law"],
    "study envelope": ["study", "envelope"],
    "closed-loop": ["closed-loop"],
    "tune": ["tune"],
    "figures": ["figures", "{tmp}/figures"],
    "train-policy": [
        "train-policy", "--logs", str(SHARED_LOGS), "--preset", "mlp_small", "--out",
        "{tmp}/policy.npz",
    ],
}  # fmt: skip


def _env(tmp) -> dict:
    return user_env(tmp / "xla")


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    return tmp_path_factory.mktemp("commands")


def test_the_table_covers_every_command():
    parser = cli.build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    names = set(sub.choices) - {"study", "serve"}
    names |= {f"study {s}" for s in cli.STUDIES}
    assert names == set(COMMANDS), names ^ set(COMMANDS)
    serve = next(a for a in sub.choices["serve"]._actions if a.dest == "target")
    assert set(serve.choices) == {"alpasim"}  # test_serve_alpasim_at_its_defaults


@pytest.mark.parametrize("name", list(COMMANDS))
def test_command_at_its_defaults(name, workdir):
    argv = [a.format(tmp=workdir) for a in COMMANDS[name]]
    if name == "refine" and not (workdir / "plans.npz").exists():  # its input, as convert makes
        _run(["convert", str(workdir / "plans.npz")], workdir)
    if name == "merge" and not (workdir / "refined").exists():  # its input, as refine makes
        if not (workdir / "plans.npz").exists():
            _run(["convert", str(workdir / "plans.npz")], workdir)
        _run(["refine", str(workdir / "plans.npz"), str(workdir / "refined")], workdir)
    t = time.perf_counter()
    proc = _run(argv, workdir)
    took = time.perf_counter() - t
    assert proc.returncode == 0, (
        f"{name} (rc {proc.returncode}, {took:.0f} s):\n{proc.stderr[-6000:]}"
    )
    assert proc.stdout.strip() or proc.stderr.strip(), f"{name} printed nothing"
    if name == "figures":
        _check_figures(workdir / "figures", proc.stdout)


def _check_figures(out, stdout: str) -> None:
    """Every figure of docs/notebooks.md's table written as a PNG, and each path printed."""
    from .test_figures import EXPECTED, PNG_MAGIC

    assert {p.name for p in out.iterdir()} == EXPECTED
    for name in EXPECTED:
        data = (out / name).read_bytes()
        assert data.startswith(PNG_MAGIC) and len(data) > 10_000, name
    printed = [w for w in stdout.split() if w.endswith(".png")]
    assert sorted(printed) == sorted(str(out / n) for n in EXPECTED)


def _run(argv, workdir):
    return subprocess.run(
        [sys.executable, "-c", PROGRAM, str(WATCHDOG_S), *argv],
        env=_env(workdir),
        cwd=workdir,
        capture_output=True,
        text=True,
        timeout=WATCHDOG_S + 60,
    )


def test_serve_alpasim_at_its_defaults(workdir):
    """The proxy (``.[alpasim]`` extra) starts with only its required options, warms up,
    listens, and exits 0 on SIGINT (Ctrl-C). Its traffic is tested over the real wire in
    tests/test_serve_alpasim.py."""
    pytest.importorskip("grpc")
    argv = ["serve", "alpasim", "--upstream", "127.0.0.1:9", "--port", "0", "--host", "127.0.0.1"]
    with subprocess.Popen(
        [sys.executable, "-c", PROGRAM, str(WATCHDOG_S), *argv],
        env=_env(workdir),
        cwd=workdir,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    ) as proc:
        try:
            deadline = time.monotonic() + WATCHDOG_S
            lines = []
            while time.monotonic() < deadline:
                line = proc.stdout.readline()
                if not line:
                    break
                lines.append(line)
                if "listening on" in line:
                    break
            listening = any("listening on" in ln for ln in lines)
            if listening:
                proc.send_signal(signal.SIGINT)
            out, err = proc.communicate(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
    assert listening, "".join(lines) + out + err[-4000:]
    assert proc.returncode == 0, err[-4000:]
