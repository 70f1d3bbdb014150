#!/usr/bin/env bash
# Set up this checkout and run the whole pipeline on the bundled demo data (the synthetic pocket time-lapse):
# synth -> ingest -> labels -> register -> stitch -> time-lapse video -> a small time-splatting model,
# then open JupyterLab on the first notebook. `./demo.sh --no-lab` stops after printing where every result is.
set -euo pipefail
cd "$(dirname "$0")"
export PIP_DISABLE_PIP_VERSION_CHECK=1
if ! python3 -c "import ptl_core, ptl_widgets, torch, pycolmap, jupyterlab" 2>/dev/null || [ ! -f ptl_widgets/static/explorer.js ]; then
  echo "== installing pocket-timelapse with its [splat] and [lab] extras (first run only: torch is large)"
  npm ci --no-audit --no-fund --loglevel=error
  npm run build
  if ! python3 -c "import torch" 2>/dev/null && ! { command -v nvidia-smi >/dev/null && nvidia-smi -L >/dev/null 2>&1; }; then
    # No NVIDIA GPU: PyTorch's CPU-only wheels (no CUDA libraries); where that index cannot be reached, the
    # install below takes the default torch from PyPI.
    python3 -m pip install -q --timeout 15 --retries 0 --index-url https://download.pytorch.org/whl/cpu torch \
      || echo "== PyTorch's CPU-only index is unreachable: installing the default torch"
  fi
  python3 -m pip install -q -e ".[splat,lab]"
fi
exec ptl run --demo demo --lab "$@"
