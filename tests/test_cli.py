"""The CLI's jax set-up (cli._setup_jax): x64 and the persistent compilation cache."""

import jax

from eco_jax import cli, runtime


def test_setup_jax_points_the_compile_cache_at_eco_jax_cache(tmp_path, monkeypatch):
    """The cache goes where ECO_JAX_CACHE says, bounded (so jax locks it with filelock, a core
    dependency: commands side by side never read a half-written entry), or is left off."""
    before = (
        jax.config.jax_compilation_cache_dir,
        jax.config.jax_enable_x64,
        jax.config.jax_compilation_cache_max_size,
    )
    try:
        monkeypatch.setenv("ECO_JAX_CACHE", str(tmp_path / "xla"))
        cli._setup_jax("float64")
        assert jax.config.jax_compilation_cache_dir == str(tmp_path / "xla")
        assert jax.config.jax_enable_x64
        assert jax.config.jax_compilation_cache_max_size == runtime.CACHE_MAX_BYTES > 0
        from jax._src import lru_cache  # jax's cache class: bounded means locked

        cache = lru_cache.LRUCache(str(tmp_path / "probe"), max_size=runtime.CACHE_MAX_BYTES)
        assert cache.eviction_enabled and (tmp_path / "probe").is_dir()
        jax.config.update("jax_compilation_cache_dir", None)
        monkeypatch.setenv("ECO_JAX_CACHE", "0")  # off: the setting is left alone
        cli._setup_jax("float64")
        assert jax.config.jax_compilation_cache_dir is None
    finally:
        jax.config.update("jax_compilation_cache_dir", before[0])
        jax.config.update("jax_enable_x64", before[1])
        jax.config.update("jax_compilation_cache_max_size", before[2])


def test_every_refining_command_takes_turn_and_guard():
    """--turn {paper,scaled,none} on every command that refines, --guard deficit where refine's
    guard applies (tune fits the weights of an unguarded objective); defaults paper / None."""
    import pytest

    parser = cli.build_parser()
    commands = {
        "demo": [],
        "refine": ["in.npz", "out"],
        "sweep": [],
        "study": ["samples"],
        "closed-loop": [],
        "tune": [],
    }
    for name, rest in commands.items():
        args = parser.parse_args([name, *rest])
        assert args.turn == "paper" and getattr(args, "guard", None) is None, name
        args = parser.parse_args([name, *rest, "--turn", "scaled"])
        assert args.turn == "scaled", name
        if name != "tune":
            assert parser.parse_args([name, *rest, "--guard", "deficit"]).guard == "deficit"
        with pytest.raises(SystemExit):
            parser.parse_args([name, *rest, "--turn", "sin"])
    assert cli.TURNS == __import__("eco_jax").cost.TURNS


def test_closed_loop_with_a_learned_policy(capsys):
    """`closed-loop --plans NAME`: the shipped policy drives (its row is named after it); both
    rows play the same scenes; an unknown policy is one line on stderr and exit 2."""
    argv = ["closed-loop", "--plans", "mlp_small", "--seeds", "1", "--steps", "3"]
    assert cli.main([*argv, "--variants", "raw,paper", "--profiles", "high"]) == 0
    out = capsys.readouterr().out
    rows = [ln.split() for ln in out.splitlines() if ln.startswith("mlp_small ")]
    assert [r[1] for r in rows] == ["raw", "paper"], out
    assert "profiles ['mlp_small']" in out  # --profiles is ignored when a policy drives
    assert cli.main(["closed-loop", "--plans", "nope", "--steps", "2"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--plans" in err[0] and "mlp" in err[0], err
