"""What a build writes after the store: the split manifests, then the configured exports.

Both run in the build process while it holds the lock, once ``frames.parquet`` and the
manifest are in place. Exports are written by writer functions looked up by format name
in the mapping the caller hands in (``dustdata build`` hands
:data:`dustdata.views.exports.EXPORTERS`): views sit above this layer, so the build names
no writer itself. Each writer is called as ``writer(build, out, **options)`` with
``out = BUILD/exports/<format>`` and ``options`` the config's ``[exports.<format>]``
table, and is itself incremental (it rewrites only what changed); what it returns, unless
None, is printed with ``str()`` as its line of the build's summary.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from dustdata.dataset.splits import SPLITS_DIR, SPLITS_FILE, SplitPlan, split_build
from dustdata.errors import BuildError

if TYPE_CHECKING:
    from collections.abc import Callable, Mapping
    from pathlib import Path

    from dustdata.dataset.config import DatasetConfig
    from dustdata.dataset.split_frames import CountedDust

    #: ``writer(build, out, **options)``; what it returns (unless None) is shown, as ``str()``, in the summary.
    ExportWriter = Callable[..., object]

#: Where a build's exports go: ``BUILD/exports/<format>/``.
EXPORTS_DIR = "exports"


def write_outputs(
    out: Path,
    config: DatasetConfig,
    exporters: Mapping[str, ExportWriter] | None,
    counted: CountedDust | None = None,
) -> list[str]:
    """Split the build, then write its exports; one summary line each.

    ``counted``: dust per frame of the recordings just built, which the split then does not
    count again in their point files (:func:`dustdata.dataset.splits.compute_splits`).

    Raises:
        BuildError: the config names an export format that ``exporters`` has no writer for.
        SplitError: the split leaks (a bug, never written).
    """
    missing = [name for name in config.exports.formats if name not in (exporters or {})]
    if missing:
        raise BuildError(
            f"{config.path}: exports.formats: no writer for {missing[0]!r} "
            "(build_dataset needs exporters=dustdata.views.exports.EXPORTERS)"
        )
    splits = split_build(out, SplitPlan.from_config(config), counted)
    lines = [f"splits: {len(splits.subsets)} subset(s) split into {SPLITS_DIR}/ (see {SPLITS_DIR}/{SPLITS_FILE})"]
    for name in config.exports.formats:
        assert exporters is not None
        result = exporters[name](out, out / EXPORTS_DIR / name, **config.exports.options_of(name))
        lines.append(f"export {name}: {EXPORTS_DIR}/{name}/" if result is None else f"export {name}: {result}")
    return lines
