#!/usr/bin/env bash
# Set up this checkout and run the whole pipeline on the bundled demo data (the synthetic pocket time-lapse):
# synth -> ingest -> labels -> register -> stitch -> time-lapse video -> a small time-splatting model,
# then open JupyterLab on the first notebook. `./demo.sh --no-lab` stops after printing where every result is.
set -euo pipefail
cd "$(dirname "$0")"
export PIP_DISABLE_PIP_VERSION_CHECK=1
if ! python3 -c "import ptl_core, ptl_widgets, torch, pycolmap" 2>/dev/null || [ ! -f ptl_widgets/static/explorer.js ]; then
  echo "== installing pocket-timelapse (first run only: torch is large)"
  npm ci --no-audit --no-fund --loglevel=error
  npm run build
  python3 -m pip install -q -e ".[test]"
fi
exec ptl run --demo demo --lab "$@"
