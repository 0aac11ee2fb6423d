"""The root command line: help on every command, config show, errors as one line."""

from __future__ import annotations

import tomllib

import pytest
import typer
from typer.testing import CliRunner

from datasets.session import Session
from robolabel import app

runner = CliRunner()


def all_commands(group=None, prefix=()):
    """Every leaf command path of the app, e.g. ("bench", "sim")."""
    group = group or typer.main.get_command(app)
    for name, cmd in group.commands.items():
        if hasattr(cmd, "commands"):
            yield from all_commands(cmd, (*prefix, name))
        else:
            yield (*prefix, name)


def test_documented_commands_exist():
    names = {" ".join(c) for c in all_commands()}
    for expected in (
        "collect",
        "demo",
        "config show",
        "sim objects",
        "sim controller",
        "devices",
        "bench sim",
    ):
        assert expected in names


@pytest.mark.parametrize("command", sorted(all_commands()), ids=" ".join)
def test_every_command_has_help(command):
    result = runner.invoke(app, [*command, "--help"])
    assert result.exit_code == 0, result.output
    assert "Usage" in result.output
    # a docstring of its own, not an empty help
    assert len(result.output.split("Options")[0].strip().splitlines()) >= 2


def test_config_show_is_loadable_toml_that_collect_accepts(tmp_path):
    result = runner.invoke(app, ["config", "show"])
    assert result.exit_code == 0, result.output
    data = tomllib.loads(result.output)
    assert data["robot"]["sim"]["repeatability_m"] == pytest.approx(3e-5)
    assert data["camera"]["sim"]["width"] == 640
    config = tmp_path / "robolabel.toml"
    config.write_text(result.output)
    result = runner.invoke(
        app,
        [
            "collect",
            "--config",
            str(config),
            "--objects",
            "crayola_box",
            "--grid",
            "center",
            "--auto-place",
            "--out",
            str(tmp_path / "s"),
        ],
    )
    assert result.exit_code == 0, result.output
    assert len(Session.open(tmp_path / "s").captures()) == 2 + 1  # + the closing drift check


def test_sim_objects_lists_the_catalog():
    result = runner.invoke(app, ["sim", "objects", "--json"])
    assert result.exit_code == 0
    import json

    rows = json.loads(result.output)
    assert len(rows) >= 12
    cats = {c for r in rows for c in r["categories"]}
    for needed in ("textured", "plain", "thin", "no_depth", "dark_specular", "deformable", "small"):
        assert needed in cats


def test_session_errors_are_one_red_line(tmp_path):
    result = runner.invoke(app, ["collect", "--resume", str(tmp_path / "nowhere")])
    assert result.exit_code == 1
    assert "Traceback" not in result.output
    assert len(result.output.strip().splitlines()) == 1


def test_help_paragraphs_wrap_at_the_terminal_not_at_the_docstring():
    """Typer's Rich help keeps a docstring's own line breaks and wraps again at the
    terminal: every command's help has its paragraphs joined (an "Example" line apart)."""
    from robolabel import reflowed

    text = "Say it.\n\nOne line\n    and its rest.\nExample: robolabel x\n\nLast."
    assert reflowed(text) == "Say it.\n\nOne line and its rest.\nExample: robolabel x\n\nLast."
    group = typer.main.get_command(app)
    for path in all_commands():
        cmd = group
        for name in path:
            cmd = cmd.commands[name]
        for paragraph in (cmd.help or "").split("\n\n"):
            lines = paragraph.split("\n")
            assert all(line.startswith("Example") for line in lines[1:]), (path, paragraph)
