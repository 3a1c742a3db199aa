"""The export writers by format name: what ``[exports] formats`` and ``dustdata build`` use.

Every writer is called as ``writer(build, out, **options)``: ``build`` the build folder,
``out`` the export folder (``BUILD/exports/<format>`` from ``dustdata build``, ``--out`` from
``dustdata export``), ``options`` the config's ``[exports.<format>]`` table as keyword
arguments. It writes incrementally (only what changed) and may return a one-line summary
(a ``str``, or an object whose ``str()`` is one), which the build prints.

A writer's module is imported when it first writes: every ``dustdata build`` names this
table, most write no export, and the S3DIS writer's text kernel needs numba.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from collections.abc import Mapping
    from pathlib import Path

    from dustdata.build.outputs import ExportWriter


@dataclass(frozen=True, slots=True)
class _Writer:
    """An export writer named by module and function, imported when called."""

    module: str
    function: str

    def __call__(self, build: Path, out: Path, **options: object) -> object:
        writer: ExportWriter = getattr(importlib.import_module(self.module), self.function)
        return writer(build, out, **options)


#: Format name -> writer, as ``[exports] formats`` names them.
EXPORTERS: Mapping[str, ExportWriter] = {
    "parquet": _Writer("dustdata.views.parquet", "write_parquet"),
    "s3dis": _Writer("dustdata.views.s3dis", "write_s3dis"),
    "kitti": _Writer("dustdata.views.kitti", "write_kitti"),
}
