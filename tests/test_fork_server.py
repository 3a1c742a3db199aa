"""The local pool's fork server is started early only when a first or forced build will run a local pool."""

from __future__ import annotations

import json
import subprocess
import sys

PROBE = """
import json, psutil
from dustdata.build.executors import start_fork_server

def servers():
    return sum("multiprocessing.forkserver" in " ".join(child.cmdline()) for child in psutil.Process().children())

start_fork_server(1)
one_job = servers()
start_fork_server(2, "ray")
ray = servers()
start_fork_server(2, every_recording=False)  # a rebuild: it may need no pool
rebuild = servers()
start_fork_server(2)
pool = servers()
start_fork_server(2)  # already running: not a second one
print(json.dumps([one_job, ray, rebuild, pool, servers()]))
"""


def test_fork_server_starts_only_for_a_first_build_in_a_local_pool_and_once() -> None:
    completed = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, check=True)
    assert json.loads(completed.stdout) == [0, 0, 0, 1, 1]
