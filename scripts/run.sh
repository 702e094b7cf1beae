#!/usr/bin/env bash
# Opens JupyterLab on the quickstart notebook; without it, runs the headless demo.
set -euo pipefail
cd "$(dirname "$0")/.."
nb=notebooks/01_quickstart.ipynb
if [ -f "$nb" ]; then
    args=()
    [ "$(id -u)" = 0 ] && args+=(--allow-root)
    exec .venv/bin/jupyter lab "${args[@]}" "$nb"
else
    exec .venv/bin/python -m prefrl_nb.demo
fi
