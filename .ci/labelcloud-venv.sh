#!/usr/bin/env bash
# A venv of its own for labelCloud (PyPI `labelcloud`), the annotation tool that
# `dustdata labelcloud export` writes projects for: the tests marked `labelcloud` run its
# point cloud and segmentation handlers in this interpreter ($LABELCLOUD_PYTHON).
#
# Idempotent: a venv that already imports labelCloud's handlers is left as it is. Its open3d
# wheel needs Debian's libusb-1.0-0, installed when missing.
set -euo pipefail
cd "$(dirname "$0")/.."

VENV=.venv-labelcloud
PIN="labelcloud==1.1.1"

if ! ldconfig -p | grep -q 'libusb-1\.0\.so\.0'; then
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null
fi

# labelCloud writes .labelCloud.log into the folder it is imported from: probe elsewhere.
probe() {
    (cd "$(mktemp -d)" && QT_QPA_PLATFORM=offscreen "$1" -c \
        'import labelCloud.io.labels.config; from labelCloud.io.segmentations import BaseSegmentationHandler' \
        >/dev/null 2>&1)
}

if [ -x "$VENV/bin/python" ] && probe "$PWD/$VENV/bin/python"; then
    exit 0
fi
rm -rf "$VENV"
python3 -m venv "$VENV"
"$VENV/bin/python" -m pip install --quiet --upgrade pip
"$VENV/bin/python" -m pip install --quiet "$PIN"
if ! probe "$PWD/$VENV/bin/python"; then
    echo "labelcloud-venv: $PIN installed but its handlers do not import" >&2
    exit 1
fi
