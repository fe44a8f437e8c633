#!/usr/bin/env bash
# Creates .venv/ in the repository root and installs zenloc with its test tools.
# Idempotent: a second run only checks that everything is there.
set -euo pipefail
cd "$(dirname "$0")"
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
.venv/bin/python -m pip install --quiet --upgrade pip
.venv/bin/python -m pip install --quiet -e ".[test,bench]"
.venv/bin/zenloc --help > /dev/null
echo "zenloc is set up in $(pwd)/.venv (run .venv/bin/zenloc --help)"
