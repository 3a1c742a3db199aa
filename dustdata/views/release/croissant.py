"""``croissant.json``: MLCommons Croissant 1.1 metadata of a release, for ``mlcroissant`` and search engines.

One FileObject per data file (with its sha256) and a FileSet over ``data/*.parquet`` from
which the ``point_clouds`` record set reads: the frame keys, the pose, and every point
column as an array. A ``splits`` record set (``cr:Split``) names train, validation and test,
and the ``point_clouds/split`` field takes its value from the file name: filtering on it
(``records("point_clouds", filters={"point_clouds/split": "test"})``) reads the test files
only. ``docs/release.md`` shows how.
"""

from __future__ import annotations

import json
from typing import TYPE_CHECKING, Any

import pyarrow as pa
import pyarrow.parquet as pq

from dustdata.dataset.integrity import file_sha256
from dustdata.views.parquet import HF_SPLITS, ROW_SCHEMA
from dustdata.views.release.contents import data_files
from dustdata.views.release.layout import DATA_DIR
from dustdata.views.release.provenance import release_date

if TYPE_CHECKING:
    from pathlib import Path

    from dustdata.views.release.metadata import ReleaseMetadata

CONFORMS_TO = "http://mlcommons.org/croissant/1.1"
FILE_SET = "parquet-files"
RECORD_SET = "point_clouds"
SPLITS_SET = "splits"
PARQUET_TYPE = "application/x-parquet"
#: The split of a data file, from its path relative to the release (``data/test-00000-of-00002.parquet``).
#: mlcroissant turns it into a glob when filtering (the group replaced by the split's name), so it
#: holds nothing a glob cannot say: ``{5}`` or ``[0-9]`` would give a pattern matching no file.
SPLIT_REGEX = rf"^{DATA_DIR}/(train|validation|test)-.*\.parquet$"
_SPLIT_URLS = {
    "train": "cr:TrainingSplit",
    "validation": "cr:ValidationSplit",
    "test": "cr:TestSplit",
}
_LICENSES = {
    "cc-by-4.0": "https://creativecommons.org/licenses/by/4.0/",
    "cc0-1.0": "https://creativecommons.org/publicdomain/zero/1.0/",
}

_CONTEXT: dict[str, Any] = {
    "@language": "en",
    "@vocab": "https://schema.org/",
    "sc": "https://schema.org/",
    "cr": "http://mlcommons.org/croissant/",
    "rai": "http://mlcommons.org/croissant/RAI/",
    "dct": "http://purl.org/dc/terms/",
    "arrayShape": "cr:arrayShape",
    "citeAs": "cr:citeAs",
    "column": "cr:column",
    "conformsTo": "dct:conformsTo",
    "containedIn": "cr:containedIn",
    "data": {"@id": "cr:data", "@type": "@json"},
    "dataType": {"@id": "cr:dataType", "@type": "@vocab"},
    "equivalentProperty": "cr:equivalentProperty",
    "examples": {"@id": "cr:examples", "@type": "@json"},
    "extract": "cr:extract",
    "field": "cr:field",
    "fileProperty": "cr:fileProperty",
    "fileObject": "cr:fileObject",
    "fileSet": "cr:fileSet",
    "format": "cr:format",
    "includes": "cr:includes",
    "isArray": "cr:isArray",
    "isLiveDataset": "cr:isLiveDataset",
    "jsonPath": "cr:jsonPath",
    "key": "cr:key",
    "md5": "cr:md5",
    "parentField": "cr:parentField",
    "path": "cr:path",
    "recordSet": "cr:recordSet",
    "references": "cr:references",
    "regex": "cr:regex",
    "repeated": "cr:repeated",
    "replace": "cr:replace",
    "samplingRate": "cr:samplingRate",
    "separator": "cr:separator",
    "source": "cr:source",
    "subField": "cr:subField",
    "transform": "cr:transform",
}


def _data_type(kind: pa.DataType) -> str:
    if pa.types.is_string(kind):
        return "sc:Text"
    if pa.types.is_floating(kind):
        return "sc:Float"
    return "sc:Integer"


def _field(name: str, kind: pa.DataType) -> dict[str, Any]:
    """A field of the point cloud record set, read from the Parquet column ``name``."""
    field: dict[str, Any] = {
        "@type": "cr:Field",
        "@id": f"{RECORD_SET}/{name}",
        "name": name,
        "source": {"fileSet": {"@id": FILE_SET}, "extract": {"column": name}},
    }
    if pa.types.is_fixed_size_list(kind):
        field |= {"dataType": _data_type(kind.value_type), "isArray": True, "arrayShape": str(kind.list_size)}
    elif pa.types.is_list(kind):
        field |= {"dataType": _data_type(kind.value_type), "isArray": True, "arrayShape": "-1"}
    else:
        field["dataType"] = _data_type(kind)
    return field


def _splits_record_set() -> dict[str, Any]:
    return {
        "@type": "cr:RecordSet",
        "@id": SPLITS_SET,
        "name": SPLITS_SET,
        "dataType": "cr:Split",
        "key": {"@id": f"{SPLITS_SET}/name"},
        "field": [
            {"@type": "cr:Field", "@id": f"{SPLITS_SET}/name", "name": "name", "dataType": "sc:Text"},
            {"@type": "cr:Field", "@id": f"{SPLITS_SET}/url", "name": "url", "dataType": "sc:URL"},
        ],
        "data": [
            {f"{SPLITS_SET}/name": split, f"{SPLITS_SET}/url": _SPLIT_URLS[split]} for split in HF_SPLITS.values()
        ],
    }


def _point_record_set(schema: pa.Schema = ROW_SCHEMA) -> dict[str, Any]:
    split_field = {
        "@type": "cr:Field",
        "@id": f"{RECORD_SET}/split",
        "name": "split",
        "dataType": ["sc:Text", "cr:Split"],
        "references": {"field": {"@id": f"{SPLITS_SET}/name"}},
        "source": {
            "fileSet": {"@id": FILE_SET},
            "extract": {"fileProperty": "fullpath"},
            "transform": {"regex": SPLIT_REGEX},
        },
    }
    return {
        "@type": "cr:RecordSet",
        "@id": RECORD_SET,
        "name": RECORD_SET,
        "description": "One point cloud per record: its keys and pose, every point column as an array.",
        "field": [split_field, *(_field(field.name, field.type) for field in schema)],
    }


def _data_schema(release: Path) -> pa.Schema:
    """The rows' schema as the data files have it (the row schema, plus any carried columns)."""
    paths = data_files(release / DATA_DIR)
    return pq.read_schema(paths[0]) if paths else ROW_SCHEMA


def croissant_document(release: Path, metadata: ReleaseMetadata) -> dict[str, Any]:
    """The Croissant metadata of the release being written at ``release`` (its ``data/`` complete)."""
    files = [
        {
            "@type": "cr:FileObject",
            "@id": path.relative_to(release).as_posix(),
            "name": path.name,
            "contentUrl": path.relative_to(release).as_posix(),
            "encodingFormat": PARQUET_TYPE,
            "sha256": file_sha256(path),
        }
        for path in data_files(release / DATA_DIR)
    ]
    file_set = {
        "@type": "cr:FileSet",
        "@id": FILE_SET,
        "name": FILE_SET,
        "encodingFormat": PARQUET_TYPE,
        "includes": f"{DATA_DIR}/*.parquet",
    }
    document: dict[str, Any] = {
        "@context": _CONTEXT,
        "@type": "sc:Dataset",
        "conformsTo": CONFORMS_TO,
        "name": metadata.name,
        "description": metadata.description or f"{metadata.name}: LiDAR point clouds labeled dust or non-dust.",
        "version": metadata.version,
        "citeAs": metadata.citation,
        "url": "README.md",
        "keywords": ["lidar", "point cloud", "dust", "semantic segmentation"],
        "distribution": [*files, file_set],
        "recordSet": [_splits_record_set(), _point_record_set(_data_schema(release))],
    }
    if metadata.license:
        document["license"] = _LICENSES.get(metadata.license.lower(), metadata.license)
    date = release_date()
    if date is not None:
        document["datePublished"] = date
    return document


def croissant_text(release: Path, metadata: ReleaseMetadata) -> str:
    """``croissant.json``'s text (two-space indent, keys in a fixed order)."""
    return json.dumps(croissant_document(release, metadata), indent=2) + "\n"
