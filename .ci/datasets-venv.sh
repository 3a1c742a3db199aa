#!/usr/bin/env bash
# A side venv with Hugging Face `datasets`, the real consumer of `dustdata export parquet`.
#
# Idempotent: does nothing when the venv already imports datasets>=3 and pyarrow. Prints (alone on
# stdout) the venv's interpreter, which .ci/run exports as DATASETS_PYTHON for the tests that load our
# Parquet export with `datasets.load_dataset` (tests/test_export_parquet.py). `datasets` is
# never a dependency of dustdata: it is a consumer, and its pins are its own.
set -euo pipefail
cd "$(dirname "$0")/.."

VENV=${DATASETS_VENV:-.venv-datasets}
PYTHON=${PYTHON:-python3}
probe='import datasets, pyarrow; assert int(datasets.__version__.split(".")[0]) >= 3'
if [ ! -x "$VENV/bin/python" ] || ! "$VENV/bin/python" -c "$probe" 2>/dev/null; then
    {
        "$PYTHON" -m venv "$VENV"
        "$VENV/bin/python" -m pip install --quiet --upgrade pip
        "$VENV/bin/python" -m pip install --quiet 'datasets>=3' pyarrow
    } 1>&2  # stdout is the interpreter's path only
    "$VENV/bin/python" -c "$probe"
fi
case "$VENV" in
    /*) echo "$VENV/bin/python" ;;
    *) echo "$PWD/$VENV/bin/python" ;;
esac
