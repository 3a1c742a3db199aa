"""The command line's own process skips the interpreter's last collection; an in-process caller keeps its collector."""

from __future__ import annotations

import gc
import os
import subprocess
import sys
from pathlib import Path

import pytest

from dustdata import __version__
from dustdata.cli import main

ROOT = Path(__file__).resolve().parents[1]


def test_an_in_process_call_freezes_nothing(capsys: pytest.CaptureFixture[str]) -> None:
    frozen = gc.get_freeze_count()
    with pytest.raises(SystemExit) as exited:
        main(["--version"])
    assert exited.value.code == 0
    assert __version__ in capsys.readouterr().out
    assert gc.get_freeze_count() == frozen


def test_the_command_line_process_freezes_its_objects_before_it_exits() -> None:
    probe = (
        "import atexit, gc, sys\n"
        "from dustdata.cli import main\n"
        "atexit.register(lambda: print('frozen', gc.get_freeze_count() > 0))\n"
        "sys.argv = ['dustdata', '--version']\n"
        "main()\n"
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    done = subprocess.run([sys.executable, "-P", "-c", probe], capture_output=True, text=True, env=env, check=False)
    assert done.returncode == 0, done.stderr
    assert __version__ in done.stdout
    assert done.stdout.splitlines()[-1] == "frozen True"
