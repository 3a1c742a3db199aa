"""Reference models shared by the recordings of one build that use the same reference.

Several recordings of a drive are often compared with one dust-free reference
drive (``reference = { path = "raw/clean" }``); building its map once per build
process, not once per recording, saves decoding and accumulating its sweeps.
The cache is keyed by everything the model depends on (the reference's
files (path, size and times), its frame selection, the source options, the range filter and the
pre-label parameters), so a hit gives the very model a fresh build would.
It is an object the task runner owns and hands to each task; pickled into
another process it arrives empty (a worker builds what it needs itself).
"""

from __future__ import annotations

from collections import OrderedDict
from typing import TYPE_CHECKING, Any, TypeVar

if TYPE_CHECKING:
    from collections.abc import Callable

Model = TypeVar("Model")

#: References kept: recordings sharing one usually follow each other.
_KEPT = 2


class ReferenceCache:
    """Built reference models by key, the ``_KEPT`` most recently used."""

    def __init__(self) -> None:
        """An empty cache."""
        self._models: OrderedDict[str, Any] = OrderedDict()

    def get(self, key: str) -> Any | None:
        """The model built for ``key``, or None."""
        model = self._models.get(key)
        if model is not None:
            self._models.move_to_end(key)
        return model

    def put(self, key: str, model: object) -> None:
        """Keep ``model`` for ``key``, dropping the least recently used beyond ``_KEPT``."""
        self._models[key] = model
        self._models.move_to_end(key)
        while len(self._models) > _KEPT:
            self._models.popitem(last=False)

    def get_or_build(self, key: str | None, build: Callable[[], Model], kind: type[Model]) -> Model:
        """The ``kind`` model kept for ``key``, else ``build()`` kept for it (``key`` None: built, not kept)."""
        model = None if key is None else self.get(key)
        if isinstance(model, kind):
            return model
        built = build()
        if key is not None:
            self.put(key, built)
        return built

    def __len__(self) -> int:
        """How many models are kept."""
        return len(self._models)

    def __getstate__(self) -> dict[str, Any]:
        """Pickled (sent to a worker process) without its models: they are large and rebuilt there."""
        return {}

    def __setstate__(self, state: dict[str, Any]) -> None:
        """Arrives empty in the other process."""
        del state
        self._models = OrderedDict()
