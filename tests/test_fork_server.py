"""The local pool's fork server is started early only when a first or forced build will run a local pool."""

from __future__ import annotations

import json
import subprocess
import sys
from typing import TYPE_CHECKING

import pytest

if TYPE_CHECKING:
    from pathlib import Path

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


ENDED = """
import json, psutil, multiprocessing.forkserver as forkserver
from dustdata.build.executors import end_fork_server, run_tasks, start_fork_server

start_fork_server(2)
first = forkserver._forkserver._forkserver_pid
end_fork_server()
ended = psutil.Process(first).status() == psutil.STATUS_ZOMBIE  # gone on return, not reaped (multiprocessing does)
results = run_tasks(abs, [-1, -2], jobs=2)  # a later pool gets a new server
print(json.dumps([ended, forkserver._forkserver._forkserver_pid not in (None, first), results]))
"""


def test_an_ended_fork_server_is_gone_at_once_and_a_later_pool_starts_another() -> None:
    completed = subprocess.run([sys.executable, "-c", ENDED], capture_output=True, text=True, check=False, timeout=120)
    assert completed.returncode == 0, completed.stderr
    assert json.loads(completed.stdout) == [True, True, [1, 2]]


BUILD_PROCESS_IMPORTS = """
import json, sys
from pathlib import Path
import dustdata.cli, dustdata.build.pipeline
from dustdata.views.exports import EXPORTERS
from dustdata.dataset.config import load_config
load_config(Path(sys.argv[1]))
print(json.dumps(sorted(name for name in ("scipy", "numba", "rosbags") if name in sys.modules)))
"""

PRELOAD_COVERS_WORKER = """
import importlib, json, sys
from dustdata.build.executors import _PRELOAD
for name in _PRELOAD:
    importlib.import_module(name)
before = set(sys.modules)
from dustdata.steps.prelabel.moving import MovingReference, prelabel_moving
from dustdata.steps.prelabel.moving_cues import SolidObjects
from dustdata.steps.prelabel.static import StaticLabeler, StaticReference
from dustdata.steps.temporal import temporal_columns
from scipy.spatial import cKDTree
print(json.dumps(sorted(set(sys.modules) - before)))
"""


def test_build_process_does_not_import_the_labelers_or_the_text_kernel(tmp_path: Path) -> None:
    """The process that hands out tasks needs neither scipy nor numba: their imports would delay the first task."""
    config = tmp_path / "dataset.toml"
    config.write_text(
        '[dataset]\nname = "x"\nversion = "1.0.0"\n'
        '[[subsets]]\nname = "in"\nkind = "static"\nsplit = [80, 10, 10]\n'
        '[[subsets]]\nname = "out"\nkind = "moving"\nsplit = [80, 10, 10]\n'
        '[[recordings]]\nsubset = "in"\nname = "a"\npath = "a.pcap"\nreference = { frames = "0:2" }\n'
        '[[recordings]]\nsubset = "out"\nname = "b"\npath = "b.bag"\nreference = { path = "c.bag" }\n'
    )
    completed = subprocess.run(
        [sys.executable, "-c", BUILD_PROCESS_IMPORTS, str(config)], capture_output=True, text=True, check=False
    )
    assert completed.returncode == 0, completed.stderr
    assert json.loads(completed.stdout) == []


def test_fork_server_preload_holds_everything_a_worker_labels_with() -> None:
    """What the worker imports when it labels is already loaded in the fork server (paid once, not per worker)."""
    completed = subprocess.run(
        [sys.executable, "-c", PRELOAD_COVERS_WORKER], capture_output=True, text=True, check=True
    )
    assert json.loads(completed.stdout) == []


def test_prelabel_package_names_resolve_to_their_modules() -> None:
    import dustdata.steps.prelabel as prelabel
    from dustdata.steps.prelabel import moving, static_cues, voxels

    assert prelabel.MovingReference is moving.MovingReference
    assert prelabel.solid_foreground is static_cues.solid_foreground
    assert prelabel.voxel_keys is voxels.voxel_keys
    for name in prelabel.__all__:
        assert getattr(prelabel, name) is not None
    with pytest.raises(AttributeError, match="no attribute 'nothing'"):
        _ = prelabel.nothing  # type: ignore[attr-defined]
