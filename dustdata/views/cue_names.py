"""Names of the pre-labeling cues for people and paths, derived from the pre-labeler's own enum.

The store's optional ``prelabel_cue`` column holds the codes of
:class:`dustdata.steps.prelabel.Cue`; every view names them from that enum, so a cue added
there is named everywhere without a change here. A code this version does not know (a store
written by a newer dustdata) is ``cue N``.
"""

from __future__ import annotations

from dustdata.steps.prelabel import Cue


def cue_name(code: int) -> str:
    """The cue's name for people: ``second return``; ``cue N`` for a code the enum lacks."""
    try:
        return Cue(code).name.lower().replace("_", " ")
    except ValueError:
        return f"cue {code}"


def cue_key(code: int) -> str:
    """The cue's name as a key or an entity path part: ``second_return``; ``cue_N`` for an unknown code."""
    return cue_name(code).replace(" ", "_")
