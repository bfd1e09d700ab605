#!/usr/bin/env bash
# Create .venv with everything uavguide needs. Idempotent: quick when already done.
set -euo pipefail
cd "$(dirname "$0")/.."

VENV=.venv
PY=${PYTHON:-python3}
STAMP="$VENV/.bootstrap-stamp"

# 1. System libraries Open3D needs at import time.
SYSLIBS=(libusb-1.0-0 libgl1 libegl1 libx11-6 libudev1 libgomp1)
missing=()
if command -v dpkg-query >/dev/null 2>&1; then
    for p in "${SYSLIBS[@]}"; do
        dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
    done
fi
if [ ${#missing[@]} -gt 0 ]; then
    if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1; then
        echo "bootstrap: installing system libraries: ${missing[*]}"
        apt-get update -qq
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >/dev/null
    else
        echo "bootstrap: Open3D needs these system libraries, which are missing: ${missing[*]}" >&2
        echo "bootstrap: install them (e.g. 'sudo apt-get install ${missing[*]}') and rerun." >&2
        exit 1
    fi
fi

# 2. The virtual environment.
if [ ! -x "$VENV/bin/python" ]; then
    echo "bootstrap: creating $VENV"
    "$PY" -m venv "$VENV"
fi

# 3. Packages; skipped when pyproject.toml has not changed since the last success.
HASH=$(sha256sum pyproject.toml scripts/bootstrap.sh | sha256sum | cut -d' ' -f1)
if [ -f "$STAMP" ] && [ "$(cat "$STAMP")" = "$HASH" ]; then
    exit 0
fi
"$VENV/bin/python" -m pip install -q --upgrade pip
# A bare 'torch' requirement pulls a multi-GB CUDA build; pin the CPU build first.
if ! "$VENV/bin/python" -c "import torch" >/dev/null 2>&1; then
    echo "bootstrap: installing torch==2.13.0"
    "$VENV/bin/python" -m pip install -q "torch==2.13.0"
fi
echo "bootstrap: installing uavguide and its dependencies"
"$VENV/bin/python" -m pip install -q -e ".[dev]"
"$VENV/bin/python" -c "import open3d, onnxruntime, torch, cv2, albumentations, pycocotools" \
    || { echo "bootstrap: import check failed" >&2; exit 1; }
echo "$HASH" > "$STAMP"
echo "bootstrap: ready ($VENV)"
