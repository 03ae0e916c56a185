import subprocess
import sys

from capture.cli import main


def test_no_command_prints_help_and_fails(capsys):
    assert main([]) == 2
    assert "COMMAND" in capsys.readouterr().out


def test_console_script_runs_in_a_subprocess():
    proc = subprocess.run([sys.executable, "-m", "capture.cli", "--version"], capture_output=True, text=True)
    assert proc.returncode == 0
    assert proc.stdout.startswith("markerlab ")
