"""The command-line layer: help everywhere, one-line errors with documented exit codes, chaining, man pages."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from probetool.cli import cli
from probetool.image_io import write_image

COMMANDS = sorted(cli.commands)


def test_top_level_help_lists_registered_commands(run_cli):
    code, out, err = run_cli("--help")
    assert code == 0
    for name in COMMANDS:
        assert name in out
    assert "Exit codes" in out


@pytest.mark.parametrize("name", COMMANDS)
def test_every_command_has_help_with_examples(run_cli, name):
    code, out, err = run_cli(name, "--help")
    assert code == 0, err
    assert "Usage: probetool " in out
    assert "Example" in out, f"'{name} --help' has no examples"


def test_unknown_option_is_one_line_exit_2(run_cli):
    code, out, err = run_cli("info", "--no-such-option")
    assert code == 2
    assert err.count("\n") == 1 and "no such option" in err.lower()
    assert "Traceback" not in err and out == ""


def test_unknown_command_exit_2(run_cli):
    code, _, err = run_cli("no-such-command")
    assert code == 2 and err.count("\n") == 1


def test_missing_file_is_one_line_exit_2(run_cli, tmp_path):
    code, out, err = run_cli("info", tmp_path / "missing.exr")
    assert code == 2 and err.strip().endswith("no such file") and err.count("\n") == 1


def test_garbage_file_is_one_line_exit_2(run_cli, tmp_path):
    junk = tmp_path / "junk.exr"
    junk.write_bytes(b"\x00garbage" * 50)
    code, _, err = run_cli("info", junk)
    assert code == 2 and "cannot read image" in err and err.count("\n") == 1


def test_json_goes_to_stdout_and_messages_to_stderr(run_cli, tmp_path):
    path = write_image(tmp_path / "a.exr", np.ones((4, 6, 3), np.float32))
    code, out, err = run_cli("--json", "info", path)
    assert code == 0
    summary = json.loads(out)
    assert summary["stage"] == "info" and summary["files"][0]["width"] == 6
    code, out, err = run_cli("info", path)
    assert code == 0 and out == "" and "4" in err


def test_chaining_runs_every_stage_in_one_process(run_cli, tmp_path):
    a = write_image(tmp_path / "a.exr", np.ones((4, 6, 3), np.float32))
    b = write_image(tmp_path / "b.hdr", np.ones((2, 8, 3), np.float32))
    code, out, err = run_cli("--json", "info", a, "info", b)
    assert code == 0, err
    lines = [json.loads(x) for x in out.splitlines()]
    assert [s["files"][0]["width"] for s in lines] == [6, 8]


def test_quiet_prints_nothing(run_cli, tmp_path):
    a = write_image(tmp_path / "a.exr", np.ones((4, 6, 3), np.float32))
    code, out, err = run_cli("-q", "info", a)
    assert code == 0 and out == "" and err == ""


def test_console_script_and_module_entry_point(tmp_path):
    result = subprocess.run([sys.executable, "-m", "probetool", "--version"], capture_output=True, text=True)
    assert result.returncode == 0 and "probetool" in result.stdout


def test_man_pages_are_current():
    from pathlib import Path

    from probetool.cli.manpages import render_all

    man = Path(__file__).resolve().parents[1] / "man"
    pages = render_all()
    on_disk = {p.name for p in man.glob("probetool*.1")}
    assert on_disk == set(pages), "man/ is stale: run python -m probetool.cli.manpages man"
    for name, text in pages.items():
        assert (man / name).read_text(encoding="utf-8") == text, f"man/{name} is stale: run python -m probetool.cli.manpages man"


def test_man_pages_do_not_depend_on_what_ran_before():
    """Click keeps a command's help option from the first context that asks for it: after a
    context without the CLI's help names (``-h``) has asked, the pages still name ``-h, --help``."""
    import click

    from probetool.cli import cli
    from probetool.cli.manpages import render_all

    before = render_all()
    root = click.Context(cli, info_name="probetool")
    for name in cli.list_commands(root):
        command = cli.get_command(root, name)
        command.get_help_option(click.Context(command, info_name=name))
    assert render_all() == before
    assert all("\\-h, \\-\\-help" in text for text in before.values())


def test_save_dir_keeps_the_chain_intermediates(run_cli, tmp_path):
    from probetool import sphere

    d = sphere.latlong_texel_directions(32, 16)
    env = write_image(tmp_path / "env.exr", (1.0 + 0.5 * d[..., 1:2]).repeat(3, axis=-1).astype(np.float32),
                      sample_type="float")
    code, out, err = run_cli("--json", "--save-dir", tmp_path / "keep", "cube", env, "--size", "8",
                             "sh", "-o", tmp_path / "sh.json")
    assert code == 0, err
    saved = sorted(p.name for p in (tmp_path / "keep").iterdir())
    assert any(name.startswith("00-cube-cubemap") for name in saved)
    assert any(name.startswith("01-sh-sh") and name.endswith(".json") for name in saved)
    assert [json.loads(x)["stage"] for x in out.splitlines()] == ["cube", "sh"]


def test_stage_debug_option_is_not_the_global_debug(run_cli, tmp_path):
    # `crop --debug OVERLAY.png` is a stage option; only a --debug before the first stage shows tracebacks.
    code, _, err = run_cli("crop", tmp_path / "missing.exr", "--debug", tmp_path / "overlay.png",
                           "-o", tmp_path / "ball.exr")
    assert code == 2 and "Traceback" not in err and err.count("\n") == 1
