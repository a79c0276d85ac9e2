"""Every `hil` subcommand answers --help with an explanation, and the group lists them all."""
import pytest
from click.testing import CliRunner

import cli


def test_group_help_lists_subcommands():
    result = CliRunner().invoke(cli.cli, ["--help"])
    assert result.exit_code == 0, result.output
    for name in cli.cli.commands:
        assert name in result.output


@pytest.mark.parametrize("name", sorted(cli.cli.commands))
def test_subcommand_help(name):
    result = CliRunner().invoke(cli.cli, [name, "--help"])
    assert result.exit_code == 0, result.output
    assert "Usage:" in result.output and len(result.output.splitlines()) >= 4
