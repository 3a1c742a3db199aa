"""Publishing a recording's output into the build directory, and keeping the last good one.

Workers write a recording's point file under a temporary name and hand it back
(:class:`~dustdata.build.result.Staged`); only the build process, which holds the
lock on ``--out``, renames it into place and writes the state file after it. A
worker left running after its build died therefore cannot change the dataset, and
a rebuild that fails never replaces anything: the recording's last good partition,
with its frame rows and summary from its state, stays in the dataset, marked stale.
"""

from __future__ import annotations

import dataclasses
from contextlib import suppress
from functools import partial
from typing import TYPE_CHECKING

from dustdata import __version__
from dustdata.build.result import RecordingOutcome
from dustdata.build.state import part_path, read_state, verify_partition, write_state
from dustdata.dataset.manifest import RecordingSummary

if TYPE_CHECKING:
    from pathlib import Path

    from dustdata.dataset.config import RecordingConfig


def publish(out: Path, outcome: RecordingOutcome) -> RecordingOutcome:
    """Rename a built recording's point file into place, then write its state (build process only).

    A failure to publish (a full disk) leaves the previous output as it was and becomes
    the recording's failure.
    """
    staged = outcome.staged
    if staged is None or outcome.summary is None:
        return outcome
    state = {**staged.state, "summary": outcome.summary.to_json(), "rows": outcome.rows}
    part = staged.part
    rename = None if part is None else partial(part.replace, part_path(out, outcome.name))
    try:
        write_state(out, state, before_rename=rename)
    except OSError as error:
        if part is not None:
            with suppress(OSError):
                part.unlink()
        message = f"{out}: cannot publish the build of {outcome.name}: {error.strerror or error}"
        return RecordingOutcome(outcome.name, None, error=message)
    return dataclasses.replace(outcome, staged=None)


def keep_last_good(out: Path, recording: RecordingConfig, outcome: RecordingOutcome) -> RecordingOutcome:
    """A failed recording with its last good build kept (stale); the failure alone when there is none.

    Only a build by this version of the tool whose partition is intact is kept.
    """
    if not outcome.failed or outcome.summary is not None:
        return outcome
    previous = read_state(out, outcome.name)
    if previous is None or previous.get("tool") != __version__ or not verify_partition(out, outcome.name, previous):
        return outcome
    try:
        summary = RecordingSummary.from_json(previous["summary"])
        rows = list(previous["rows"])
    except (KeyError, TypeError):
        return outcome
    summary.subset = recording.subset  # where the config has it now
    return dataclasses.replace(outcome, summary=summary, rows=rows)
