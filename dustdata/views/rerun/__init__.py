"""Visual QA in Rerun: a build's recordings as one Rerun recording (``dustdata qa``, ``docs/qa.md``).

``selection`` picks recordings and frames from the store, ``logger`` logs them frame by frame,
``reference`` rebuilds the reference model from the store, ``layout`` is the blueprint,
``qa`` writes the .rrd or feeds a viewer.
"""

from __future__ import annotations
