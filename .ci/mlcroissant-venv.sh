#!/usr/bin/env bash
# A side venv with mlcroissant, the MLCommons reader of a release's croissant.json.
#
# Idempotent: does nothing when the venv already imports mlcroissant>=1.1. Prints (alone on stdout)
# the venv's interpreter, which .ci/run exports as MLCROISSANT_PYTHON for the tests that validate a
# release's metadata and load its test split through mlcroissant (tests/test_release_croissant.py).
# mlcroissant is never a dependency of dustdata: it is a consumer, and its pins are its own.
set -euo pipefail
cd "$(dirname "$0")/.."

VENV=${MLCROISSANT_VENV:-.venv-mlcroissant}
PYTHON=${PYTHON:-python3}
probe='import mlcroissant, pyarrow; from importlib.metadata import version; assert tuple(map(int, version("mlcroissant").split(".")[:2])) >= (1, 1)'
if [ ! -x "$VENV/bin/python" ] || ! "$VENV/bin/python" -c "$probe" 2>/dev/null; then
    {
        "$PYTHON" -m venv "$VENV"
        "$VENV/bin/python" -m pip install --quiet --upgrade pip
        "$VENV/bin/python" -m pip install --quiet 'mlcroissant>=1.1' pyarrow
    } 1>&2  # stdout is the interpreter's path only
    "$VENV/bin/python" -c "$probe"
fi
case "$VENV" in
    /*) echo "$VENV/bin/python" ;;
    *) echo "$PWD/$VENV/bin/python" ;;
esac
