"""The export writers by format name: what ``[exports] formats`` and ``dustdata build`` use.

Every writer is called as ``writer(build, out, **options)``: ``build`` the build folder,
``out`` the export folder (``BUILD/exports/<format>`` from ``dustdata build``, ``--out`` from
``dustdata export``), ``options`` the config's ``[exports.<format>]`` table as keyword
arguments. It writes incrementally (only what changed) and may return a one-line summary
(a ``str``, or an object whose ``str()`` is one), which the build prints.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from dustdata.views.parquet import write_parquet

if TYPE_CHECKING:
    from collections.abc import Mapping

    from dustdata.build.outputs import ExportWriter

#: Format name -> writer. The S3DIS and SemanticKITTI views add theirs here
#: (``"s3dis": write_s3dis``, ``"kitti": write_kitti``).
EXPORTERS: Mapping[str, ExportWriter] = {
    "parquet": write_parquet,
}
