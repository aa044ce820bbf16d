"""Every command's --help opens with copy-pasteable examples (architecture: shared pieces)."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from orchardmap.cli.app import COMMAND_MODULES, app


@pytest.mark.parametrize("command", COMMAND_MODULES)
def test_every_command_help_opens_with_examples(command):
    r = CliRunner().invoke(app, [command, "--help"], terminal_width=100)
    assert r.exit_code == 0, r.output
    assert "Examples:" in r.output
    head = r.output[r.output.index("Examples:") : r.output.index("Examples:") + 300]
    assert f"orchardmap {command} " in head
    # The examples come before the option table.
    assert r.output.index("Examples:") < r.output.index("Options")
