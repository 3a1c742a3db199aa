"""The dataset config (TOML): loading, validation and per-recording effective settings.

The file is checked against the JSON schema shipped in the package
(``dustdata/schemas/config.schema.json``, the one source of the copy in the
repository's ``schemas/``); every error names the file and the key path (``recordings[2].reference.frames``). Processing
parameters are resolved defaults -> subset -> recording into one
:class:`RecordingConfig` per recording, whose :meth:`RecordingConfig.effective`
JSON form (paths relative to the config file) is what incremental rebuilds hash.

What only the recordings can tell (a source file that is missing, a ``frames``
slice beyond the recording's end) is checked when the recording is built, and
reported with the same file and key path.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import tomllib
from dataclasses import asdict, dataclass, field, fields
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from dustdata.errors import ConfigError
from dustdata.steps.distance import CropBox
from dustdata.steps.extract import parse_frame_slice, select_frames
from dustdata.steps.prelabel import PrelabelParams, SubsetKind
from dustdata.steps.temporal import TemporalParams

if TYPE_CHECKING:
    from collections.abc import Iterable, Iterator, Mapping, Sequence

    import jsonschema

    from dustdata.frame import Frame

EchoMode = Literal["first", "second", "merge"]
Granularity = Literal["recording", "segment"]

#: The splits in their order; a subset's ``split`` target gives their percentages in this order.
SPLIT_NAMES = ("train", "val", "test")

#: Keys of [defaults] that subsets and recordings may override.
PARAM_KEYS = (
    "min_range_m",
    "max_range_m",
    "echoes",
    "echo_tolerance_mm",
    "crop_box",
    "deskew",
    "time_source",
    "strict",
    "prelabel",
    "temporal",
)
#: Options handed to bag sources (topics come from the recording or its reference).
BAG_TOPIC_KEYS = ("points_topic", "second_return_topic", "odometry_topic")


def config_schema() -> dict[str, Any]:
    """The JSON schema every config must satisfy (shipped inside the package; edit it there)."""
    return shipped_schema("config.schema.json")


def shipped_schema(name: str) -> dict[str, Any]:
    """A JSON schema shipped inside the package (``dustdata/schemas/<name>``)."""
    text = resources.files("dustdata").joinpath(f"schemas/{name}").read_text(encoding="utf-8")
    schema: dict[str, Any] = json.loads(text)
    return schema


@dataclass(frozen=True, slots=True)
class Params:
    """Processing parameters of one recording after defaults/subset/recording overrides."""

    min_range_m: float = 0.3
    max_range_m: float = 50.0
    echoes: EchoMode = "merge"
    echo_tolerance_mm: float = 50.0
    crop_box: CropBox | None = None
    deskew: bool | None = None
    time_source: str | None = None
    strict: bool | None = None
    prelabel: PrelabelParams = PrelabelParams()
    temporal: TemporalParams | None = None  # the temporal feature columns; None: not computed


@dataclass(frozen=True, slots=True)
class SourceSpec:
    """Where a recording's sweeps come from and which of them to use.

    ``config`` and the ``*_key`` fields say where in the config file each
    value was given, for messages (``dataset.toml: recordings[3].path``);
    they are not part of the effective config.
    """

    path: Path
    meta: Path | tuple[Path, ...] | None  # several: one per sensor of a capture
    frames: str
    topics: tuple[tuple[str, str], ...] = ()
    config: Path | None = None
    path_key: str = "path"
    meta_key: str = "meta"
    frames_key: str = "frames"
    sensor: str | None = None  # the serial of the capture's sensor to read

    def selection(self) -> slice:
        """The frame slice (validated at load time)."""
        return parse_frame_slice(self.frames)

    def select(self, frames: Iterable[Frame], *, skipped: int = 0) -> Iterator[Frame]:
        """The frames :meth:`selection` picks; a selection that picks none is an error naming its key.

        ``skipped``: ``frames`` go on from a pass that read the first ``skipped`` complete frames.

        Raises:
            EmptySelectionError: the recording has no frame the slice selects.
        """
        named = f"{self._where(self.frames_key)} = {self.frames!r}"
        return select_frames(frames, self.selection(), named=named, skipped=skipped)

    def check_files(self) -> None:
        """Raise when the source file or its metadata file does not exist.

        Raises:
            ConfigError: naming the config file, the key and the missing path.
        """
        metas = self.meta if isinstance(self.meta, tuple) else (self.meta,)
        for key, path in ((self.path_key, self.path), *((self.meta_key, meta) for meta in metas)):
            if path is not None and not path.exists():
                raise ConfigError(f"{self._where(key)}: {path}: no such file or directory")

    def _where(self, key: str) -> str:
        return key if self.config is None else f"{self.config}: {key}"


@dataclass(frozen=True, slots=True)
class SubsetConfig:
    """One subset: a kind of recording and a target split."""

    name: str
    kind: SubsetKind
    split: tuple[float, float, float] | None


@dataclass(frozen=True, slots=True)
class RecordingConfig:
    """Everything needed to build one recording, with absolute paths."""

    name: str
    subset: str
    kind: SubsetKind
    source: SourceSpec
    reference: SourceSpec
    truth: Path | None
    params: Params
    config_dir: Path
    config_path: Path | None = None  # for messages, with ``key`` (recordings[3]); not in :meth:`effective`
    key: str = "recording"

    def effective(self) -> dict[str, Any]:
        """JSON form of the settings that determine this recording's output.

        Paths are relative to the config file so that moving the dataset
        directory does not invalidate built recordings.
        """
        return {
            "name": self.name,
            "subset": self.subset,
            "kind": self.kind,
            "source": self._spec_json(self.source),
            "reference": self._spec_json(self.reference),
            "truth": self.relative(self.truth),
            "params": _params_json(self.params),
        }

    def effective_sha256(self) -> str:
        """Hash of :meth:`effective` (canonical JSON)."""
        return hashlib.sha256(canonical_json(self.effective()).encode()).hexdigest()

    def check_inputs(self) -> None:
        """Raise when a file the recording names (source, reference, truth) does not exist.

        Raises:
            ConfigError: naming the config file, the key (``recordings[3].path``) and the path.
        """
        self.source.check_files()
        self.reference.check_files()
        if self.truth is not None and not self.truth.exists():
            where = f"{self.key}.truth" if self.config_path is None else f"{self.config_path}: {self.key}.truth"
            raise ConfigError(f"{where}: {self.truth}: no such file or directory")

    def relative(self, path: Path | None) -> str | None:
        """``path`` relative to the config file's directory, POSIX style."""
        if path is None:
            return None
        return Path(os.path.relpath(path, self.config_dir)).as_posix()

    def _spec_json(self, spec: SourceSpec) -> dict[str, Any]:
        meta = [self.relative(path) for path in spec.meta] if isinstance(spec.meta, tuple) else self.relative(spec.meta)
        # ``sensor`` only when given: the settings of recordings without it hash as they did before it existed
        sensor = {} if spec.sensor is None else {"sensor": spec.sensor}
        return {
            "path": self.relative(spec.path),
            "meta": meta,
            "frames": spec.frames,
            "topics": dict(spec.topics),
        } | sensor


@dataclass(frozen=True, slots=True)
class SplitsConfig:
    """``[splits]``: how point clouds are assigned to train/val/test (see ``docs/splits.md``).

    ``pins`` maps recording names to the split they must go to, whole, sorted by name.
    """

    granularity: Granularity = "recording"
    segment_s: float = 5.0
    guard_s: float = 1.0
    pins: tuple[tuple[str, str], ...] = ()

    def to_json(self) -> dict[str, Any]:
        """JSON form (what ``splits/splits.json`` records as its settings)."""
        return {
            "granularity": self.granularity,
            "segment_s": self.segment_s,
            "guard_s": self.guard_s,
            "pin": dict(self.pins),
        }


@dataclass(frozen=True, slots=True)
class ExportsConfig:
    """``[exports]``: the formats ``dustdata build`` writes after the store, and their options."""

    formats: tuple[str, ...] = ()
    options: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)

    def options_of(self, name: str) -> dict[str, Any]:
        """The ``[exports.<name>]`` table (empty when not given)."""
        return dict(self.options.get(name, {}))


@dataclass(frozen=True, slots=True)
class DatasetConfig:
    """A validated config file."""

    path: Path
    name: str
    version: str
    license: str | None
    description: str | None
    subsets: tuple[SubsetConfig, ...]
    recordings: tuple[RecordingConfig, ...]
    sha256: str
    splits: SplitsConfig = SplitsConfig()
    exports: ExportsConfig = ExportsConfig()

    def subset(self, name: str) -> SubsetConfig:
        """The subset called ``name``."""
        for subset in self.subsets:
            if subset.name == name:
                return subset
        raise KeyError(name)


def canonical_json(value: Any) -> str:
    """Deterministic JSON (sorted keys, no whitespace) for hashing."""
    return json.dumps(value, sort_keys=True, separators=(",", ":"), allow_nan=False)


def key_path(parts: Sequence[str | int]) -> str:
    """``["recordings", 2, "frames"]`` -> ``recordings[2].frames``."""
    text = ""
    for part in parts:
        if isinstance(part, int):
            text += f"[{part}]"
        else:
            text += f".{part}" if text else str(part)
    return text or "<top level>"


def load_config(path: Path) -> DatasetConfig:
    """Read, validate and resolve a dataset config.

    Raises:
        ConfigError: the file is missing, is not TOML, or breaks the schema or
            a cross-reference rule; the message names the file and key path.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as error:
        raise ConfigError(f"{path}: cannot read config: {error.strerror or error}") from error
    try:
        document = tomllib.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, tomllib.TOMLDecodeError) as error:
        raise ConfigError(f"{path}: not valid TOML: {error}") from error
    validate_document(document, path)
    return _resolve(document, path, hashlib.sha256(data).hexdigest())


def validate_document(document: Mapping[str, Any], path: Path) -> None:
    """Check ``document`` against the schema; raise on the first error (by key path).

    Numbers must be finite: TOML allows ``nan`` and ``inf``, which the schema's
    bounds do not catch and no parameter means.
    """
    import jsonschema  # noqa: PLC0415 - only where configs are loaded, not in the build's workers

    _check_finite(document, path)
    validator = jsonschema.Draft202012Validator(config_schema())
    errors = sorted(validator.iter_errors(document), key=lambda error: (len(error.absolute_path), _sort_key(error)))
    if errors:
        error = errors[0]
        raise ConfigError(f"{path}: {key_path(list(error.absolute_path))}: {_message(error)}")


def _check_finite(document: Mapping[str, Any], path: Path) -> None:
    """Raise on the first ``nan`` or ``inf`` in document order, naming its key path."""
    pending: list[tuple[list[str | int], Any]] = [([], document)]
    while pending:
        parts, value = pending.pop()
        if isinstance(value, float) and not math.isfinite(value):
            raise ConfigError(f"{path}: {key_path(parts)}: {value} is not a finite number")
        if isinstance(value, dict):
            children: list[tuple[list[str | int], Any]] = [([*parts, key], item) for key, item in value.items()]
        elif isinstance(value, list):
            children = [([*parts, index], item) for index, item in enumerate(value)]
        else:
            continue
        pending.extend(reversed(children))


def _sort_key(error: jsonschema.ValidationError) -> str:
    return canonical_json([str(part) for part in error.absolute_path]) + error.message


def _message(error: jsonschema.ValidationError) -> str:
    if error.validator == "additionalProperties":
        return f"unknown key ({error.message})"
    if error.validator == "pattern" and error.absolute_path and error.absolute_path[-1] == "frames":
        return f"{error.instance!r} is not python slice syntax (e.g. '20:', '0:20', ':-5', '::2')"
    return error.message


def _resolve(document: Mapping[str, Any], path: Path, sha256: str) -> DatasetConfig:
    config_dir = path.resolve().parent
    subsets: dict[str, SubsetConfig] = {}
    subset_params: dict[str, dict[str, Any]] = {}
    for index, raw in enumerate(document["subsets"]):
        where = f"subsets[{index}]"
        if raw["name"] in subsets:
            raise ConfigError(f"{path}: {where}.name: subset {raw['name']!r} is defined twice")
        split = raw.get("split")
        if split is not None and abs(sum(split) - 100) > 1e-6:
            raise ConfigError(f"{path}: {where}.split: percentages sum to {sum(split):g}, not 100")
        subsets[raw["name"]] = SubsetConfig(
            name=raw["name"], kind=raw["kind"], split=None if split is None else (split[0], split[1], split[2])
        )
        subset_params[raw["name"]] = {key: raw[key] for key in PARAM_KEYS if key in raw}
    defaults = dict(document.get("defaults", {}))
    recordings: list[RecordingConfig] = []
    seen: set[str] = set()
    for index, raw in enumerate(document["recordings"]):
        where = f"recordings[{index}]"
        name = raw["name"]
        if name in seen:
            raise ConfigError(f"{path}: {where}.name: recording {name!r} is defined twice")
        seen.add(name)
        subset = subsets.get(raw["subset"])
        if subset is None:
            raise ConfigError(f"{path}: {where}.subset: no subset named {raw['subset']!r} (known: {sorted(subsets)})")
        merged = _merge(defaults, subset_params[subset.name], {key: raw[key] for key in PARAM_KEYS if key in raw})
        params = _params(merged, path, where)
        _check_frames(raw, path, where)
        source = SourceSpec(
            path=config_dir / raw["path"],
            meta=_meta(raw, config_dir),
            frames=raw.get("frames", ":"),
            topics=tuple((key, raw[key]) for key in BAG_TOPIC_KEYS if key in raw),
            config=path,
            path_key=f"{where}.path",
            meta_key=f"{where}.meta",
            frames_key=f"{where}.frames",
            sensor=raw.get("sensor"),
        )
        recordings.append(
            RecordingConfig(
                name=name,
                subset=subset.name,
                kind=subset.kind,
                source=source,
                reference=_reference(raw, source, config_dir, where),
                truth=None if "truth" not in raw else config_dir / raw["truth"],
                params=params,
                config_dir=config_dir,
                config_path=path,
                key=where,
            )
        )
    _check_subsets_used(document, recordings, path)
    dataset = document["dataset"]
    exports = document.get("exports", {})
    return DatasetConfig(
        path=path,
        name=dataset["name"],
        version=dataset["version"],
        license=dataset.get("license"),
        description=dataset.get("description"),
        subsets=tuple(subsets.values()),
        recordings=tuple(recordings),
        sha256=sha256,
        splits=_splits(document.get("splits", {}), subsets, recordings, path),
        exports=ExportsConfig(
            formats=tuple(exports.get("formats", ())),
            options={key: dict(value) for key, value in exports.items() if key != "formats"},
        ),
    )


def _splits(
    raw: Mapping[str, Any], subsets: Mapping[str, SubsetConfig], recordings: Sequence[RecordingConfig], path: Path
) -> SplitsConfig:
    """``[splits]`` checked against the recordings: pins name a recording of a subset with a target."""
    defaults = SplitsConfig()
    settings = SplitsConfig(
        granularity=raw.get("granularity", defaults.granularity),
        segment_s=float(raw.get("segment_s", defaults.segment_s)),
        guard_s=float(raw.get("guard_s", defaults.guard_s)),
        pins=tuple(sorted(raw.get("pin", {}).items())),
    )
    if settings.guard_s >= settings.segment_s:
        raise ConfigError(
            f"{path}: splits.guard_s: {settings.guard_s:g} s is not below segment_s {settings.segment_s:g} s"
        )
    by_name = {recording.name: recording for recording in recordings}
    for name, _ in settings.pins:
        recording = by_name.get(name)
        if recording is None:
            raise ConfigError(f"{path}: splits.pin.{name}: no recording named {name!r}")
        if subsets[recording.subset].split is None:
            raise ConfigError(
                f"{path}: splits.pin.{name}: its subset {recording.subset!r} has no split target "
                "(give it split = [...])"
            )
    return settings


def _check_frames(raw: Mapping[str, Any], path: Path, where: str) -> None:
    candidates = [("frames", raw.get("frames")), ("reference.frames", raw["reference"].get("frames"))]
    for key, text in candidates:
        if text is None:
            continue
        try:
            parse_frame_slice(text)
        except ValueError as error:
            raise ConfigError(f"{path}: {where}.{key}: {error}") from error


def _check_subsets_used(document: Mapping[str, Any], recordings: Sequence[RecordingConfig], path: Path) -> None:
    """A subset without recordings is a typo or a leftover: it would be an empty row of every table."""
    used = {recording.subset for recording in recordings}
    for index, raw in enumerate(document["subsets"]):
        if raw["name"] not in used:
            raise ConfigError(
                f'{path}: subsets[{index}] "{raw["name"]}" has no recordings '
                f'(give a recording subset = "{raw["name"]}", or remove the subset)'
            )


def _reference(raw: Mapping[str, Any], source: SourceSpec, config_dir: Path, where: str) -> SourceSpec:
    reference = raw["reference"]
    frames_key = f"{where}.reference.frames"
    if "path" not in reference:
        return SourceSpec(
            path=source.path,
            meta=source.meta,
            frames=reference.get("frames", ":"),
            topics=source.topics,
            config=source.config,
            path_key=source.path_key,
            meta_key=source.meta_key,
            frames_key=frames_key,
            sensor=source.sensor,
        )
    topics = dict(source.topics)
    topics.update({key: reference[key] for key in BAG_TOPIC_KEYS if key in reference})
    return SourceSpec(
        path=config_dir / reference["path"],
        meta=_meta(reference, config_dir),
        frames=reference.get("frames", ":"),
        topics=tuple(sorted(topics.items())),
        config=source.config,
        path_key=f"{where}.reference.path",
        meta_key=f"{where}.reference.meta",
        frames_key=frames_key,
        sensor=reference.get("sensor"),
    )


def _meta(raw: Mapping[str, Any], config_dir: Path) -> Path | tuple[Path, ...] | None:
    """The metadata file a source names, or the files (one per sensor of a capture)."""
    meta = raw.get("meta")
    if meta is None:
        return None
    if isinstance(meta, list):
        return tuple(config_dir / str(item) for item in meta)
    return config_dir / str(meta)


def _merge(*layers: Mapping[str, Any]) -> dict[str, Any]:
    """Later layers win; the ``prelabel`` table merges key by key."""
    merged: dict[str, Any] = {}
    prelabel: dict[str, Any] = {}
    for layer in layers:
        for key, value in layer.items():
            if key == "prelabel":
                prelabel.update(value)
            else:
                merged[key] = value
    merged["prelabel"] = prelabel
    return merged


def _params(merged: Mapping[str, Any], path: Path, where: str) -> Params:
    values = dict(merged)
    prelabel_values = dict(values.pop("prelabel"))
    if "neighbourhood" in prelabel_values:
        rings, columns = prelabel_values["neighbourhood"]
        prelabel_values["neighbourhood"] = (int(rings), int(columns))
    for window in ("coherence_window", "persistence_window", "map_coherence_window"):
        if window in prelabel_values:
            rings, columns = prelabel_values[window]
            prelabel_values[window] = (int(rings), int(columns))
    crop = values.pop("crop_box", None)
    temporal = values.pop("temporal", False)
    if temporal is not False:
        values["temporal"] = TemporalParams(**({} if temporal is True else temporal))
    params = Params(**values, prelabel=PrelabelParams(**prelabel_values))
    if crop is not None:
        box = CropBox(min_xyz=tuple(crop["min"]), max_xyz=tuple(crop["max"]))
        if any(low >= high for low, high in zip(box.min_xyz, box.max_xyz, strict=True)):
            raise ConfigError(f"{path}: {where}.crop_box: min must be below max on every axis")
        params = _replace_crop(params, box)
    if params.min_range_m >= params.max_range_m:
        raise ConfigError(
            f"{path}: {where}.max_range_m: {params.max_range_m:g} is not above min_range_m {params.min_range_m:g}"
        )
    return params


def _replace_crop(params: Params, box: CropBox) -> Params:
    values = {field.name: getattr(params, field.name) for field in fields(params)}
    values["crop_box"] = box
    return Params(**values)


def _params_json(params: Params) -> dict[str, Any]:
    values = asdict(params)
    values["prelabel"]["neighbourhood"] = list(params.prelabel.neighbourhood)
    values["prelabel"]["coherence_window"] = list(params.prelabel.coherence_window)
    values["prelabel"]["persistence_window"] = list(params.prelabel.persistence_window)
    values["prelabel"]["map_coherence_window"] = list(params.prelabel.map_coherence_window)
    if params.temporal is None:
        del values["temporal"]  # off: the effective config (and every hash of it) as before the key existed
    if params.crop_box is not None:
        values["crop_box"] = {"min": list(params.crop_box.min_xyz), "max": list(params.crop_box.max_xyz)}
    return values
