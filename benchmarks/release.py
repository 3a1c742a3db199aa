"""A release of a build, step by step, and the S3DIS archive codec next to gzip.

1. ``--build BUILD``: a build with split lists (e.g. the demo's, after ``dustdata split``).
2. ``make_release`` end to end (no preview), then ``verify_release``: seconds each.
3. The build's S3DIS export (areas by subset) packed into one tar per subset three ways:
   zstd through Arrow's codec (what a release writes), ``gzip`` level 6 and level 1.
   MB/s of tar input and the archive size, for each.

Prints the figures; asserts nothing.

Usage: .venv/bin/python benchmarks/release.py --build BUILD
"""

from __future__ import annotations

import argparse
import gzip
import shutil
import tarfile
import tempfile
import time
from pathlib import Path

from dustdata.views.release.archives import write_tar
from dustdata.views.release.assemble import ReleaseRequest, make_release
from dustdata.views.release.verify import verify_release
from dustdata.views.s3dis import META_DIR, write_s3dis


def _gzip_tar(archive: Path, root: Path, tops: list[str], level: int) -> None:
    with (
        archive.open("wb") as raw,
        gzip.GzipFile(filename="", mode="wb", fileobj=raw, mtime=0, compresslevel=level) as packed,
        tarfile.open(fileobj=packed, mode="w") as tar,
    ):
        for top in tops:
            tar.add(str(root / top), arcname=top)


def _size(root: Path) -> int:
    return sum(path.stat().st_size for path in root.rglob("*") if path.is_file())


def main() -> None:
    """Run the benchmark on ``--build``."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--build", type=Path, required=True)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="dustdata-release-bench-") as scratch:
        work = Path(scratch)
        started = time.perf_counter()
        summary = make_release(args.build, work / "release", ReleaseRequest("1.0.0"))
        released = time.perf_counter()
        result = verify_release(work / "release")
        verified = time.perf_counter()
        print(f"release: {released - started:.1f} s ({summary.files} files)")
        print(f"verify: {verified - released:.1f} s, ok={result.ok}")
        shutil.rmtree(work / "release")
        export = write_s3dis(args.build, work / "s3dis", areas="subset")
        areas = [
            f"Area_{index}"
            for index in range(1, len(export.area_labels) + 1)
            if (work / "s3dis" / f"Area_{index}").is_dir()
        ]
        text_mb = _size(work / "s3dis") / 1e6
        print(f"S3DIS text: {text_mb:.0f} MB in {len(areas)} areas")
        for name, pack in (
            ("zstd (release)", lambda out, tops: write_tar(out, work / "s3dis", tops)),
            ("gzip -6", lambda out, tops: _gzip_tar(out, work / "s3dis", tops, 6)),
            ("gzip -1", lambda out, tops: _gzip_tar(out, work / "s3dis", tops, 1)),
        ):
            folder = work / name.split()[0] / name.split()[-1]
            folder.mkdir(parents=True)
            start = time.perf_counter()
            for area in areas:
                pack(folder / f"{area}.tar", [area, META_DIR])
            seconds = time.perf_counter() - start
            print(f"{name:15s} {text_mb / seconds:7.1f} MB/s  {_size(folder) / 1e6:7.1f} MB")
            shutil.rmtree(folder)


if __name__ == "__main__":
    main()
