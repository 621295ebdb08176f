"""The CLI's jax set-up (cli._setup_jax): x64 and the persistent compilation cache."""

import jax

from eco_jax import cli


def test_setup_jax_points_the_compile_cache_at_eco_jax_cache(tmp_path, monkeypatch):
    before = (jax.config.jax_compilation_cache_dir, jax.config.jax_enable_x64)
    try:
        monkeypatch.setenv("ECO_JAX_CACHE", str(tmp_path / "xla"))
        cli._setup_jax("float64")
        assert jax.config.jax_compilation_cache_dir == str(tmp_path / "xla")
        assert jax.config.jax_enable_x64
        jax.config.update("jax_compilation_cache_dir", None)
        monkeypatch.setenv("ECO_JAX_CACHE", "0")  # off: the setting is left alone
        cli._setup_jax("float64")
        assert jax.config.jax_compilation_cache_dir is None
    finally:
        jax.config.update("jax_compilation_cache_dir", before[0])
        jax.config.update("jax_enable_x64", before[1])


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
