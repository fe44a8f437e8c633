#!/usr/bin/env bash
# Creates .venv/ in the repository root and installs zenloc (editable) with the service and its
# test tools; installs the system library open3d needs (libusb-1.0) and PostgreSQL (the tests
# start a throwaway cluster of their own with its initdb/pg_ctl) through apt when missing.
# Idempotent: a second run only checks that everything is there. Prints what it installed.
set -euo pipefail
cd "$(dirname "$0")"
PY=${PYTHON:-python3}
step() { printf '  %-34s' "$1"; }
ok() { printf '%s\n' "${1:-ok}"; }

echo "zenloc setup in $(pwd)"
# open3d loads libusb-1.0 at import time
step "system library libusb-1.0"
if ldconfig -p 2>/dev/null | grep -q libusb-1.0.so.0; then
  ok "present"
else
  SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO="sudo"
  { $SUDO apt-get install -y -q libusb-1.0-0 || { $SUDO apt-get update -q && $SUDO apt-get install -y -q libusb-1.0-0; }; } \
    > .setup-apt.log 2>&1 || { echo "failed (see .setup-apt.log)"; exit 1; }
  rm -f .setup-apt.log
  ok "installed (apt)"
fi
# the PostgreSQL store's tests (tests/pg.py) run initdb and pg_ctl from /usr/lib/postgresql/<version>/bin;
# no system-wide cluster is started or used
step "PostgreSQL (initdb, pg_ctl)"
if ls /usr/lib/postgresql/*/bin/initdb > /dev/null 2>&1; then
  ok "present ($(ls -d /usr/lib/postgresql/*/bin/initdb | sed 's#/usr/lib/postgresql/\([^/]*\)/.*#\1#' | sort -n | tail -1))"
else
  SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO="sudo"
  export DEBIAN_FRONTEND=noninteractive
  { $SUDO apt-get install -y -q postgresql || { $SUDO apt-get update -q && $SUDO apt-get install -y -q postgresql; }; } \
    > .setup-apt.log 2>&1 || { echo "failed (see .setup-apt.log)"; exit 1; }
  rm -f .setup-apt.log
  ok "installed (apt)"
fi
# zenloc view's browser tests: Debian's Chromium and its driver (Selenium is given
# /usr/bin/chromedriver, so it never downloads one)
step "chromium + chromium-driver"
if [ -x /usr/bin/chromium ] && [ -x /usr/bin/chromedriver ]; then
  ok "present"
else
  SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO="sudo"
  { $SUDO env DEBIAN_FRONTEND=noninteractive apt-get install -y -q chromium chromium-driver \
      || { $SUDO apt-get update -q && $SUDO env DEBIAN_FRONTEND=noninteractive apt-get install -y -q chromium chromium-driver; }; } \
    > .setup-apt.log 2>&1 || { echo "failed (see .setup-apt.log)"; exit 1; }
  rm -f .setup-apt.log
  ok "installed (apt)"
fi
step "virtual environment .venv"
if [ -x .venv/bin/python ]; then ok "present"; else "$PY" -m venv .venv && ok "created ($("$PY" --version))"; fi
step "pip"
.venv/bin/python -m pip install --quiet --disable-pip-version-check --upgrade pip > .setup-pip.log 2>&1 \
  || { echo "failed (see .setup-pip.log)"; exit 1; }
ok "$(.venv/bin/python -m pip --version | cut -d' ' -f2)"
step "zenloc[service,test] (editable)"
# the build backend's notices (editable mode) go to the log, errors still stop the setup
PYTHONWARNINGS=ignore .venv/bin/python -m pip install --quiet --disable-pip-version-check -e ".[service,test]" \
  >> .setup-pip.log 2>&1 || { echo "failed (see .setup-pip.log)"; exit 1; }
rm -f .setup-pip.log
ok "$(.venv/bin/python - <<'PY'
from importlib.metadata import version
print(", ".join(f"{p} {version(p)}" for p in ("zenloc", "gtsam", "eclipse-zenoh", "open3d-cpu", "numpy", "psycopg")))
PY
)"
step "the zenloc command"
.venv/bin/zenloc --help > /dev/null && ok ".venv/bin/zenloc"
cat <<'TXT'
next:
  .venv/bin/zenloc run datasets/intel.clf.bz2 --relations datasets/intel.relations   # the demo
  .venv/bin/pytest -q                                                                # the tests
  .venv/bin/zenloc --help                                                            # every command
TXT
