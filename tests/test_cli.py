"""The console script is installed and answers --help / --version (pyulog style: real process)."""

import subprocess
import sys

from onboard import __version__


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "offboard.cli", *args], capture_output=True, text=True, timeout=60
    )


def test_version():
    out = _run("--version")
    assert out.returncode == 0
    assert out.stdout.strip() == f"giveway {__version__}"


def test_help_lists_subcommands():
    out = _run("--help")
    assert out.returncode == 0, out.stderr
    assert "usage: giveway" in out.stdout


def test_unknown_subcommand_is_an_error():
    out = _run("fly-to-the-moon")
    assert out.returncode == 2
    assert "invalid choice" in out.stderr
