#!/usr/bin/env bash
# Create .venv in the checkout and install the project editable with all its extras.
# Re-running is cheap: the install is skipped while pyproject.toml is unchanged.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null 2>&1 || PY=python3
if [ ! -x .venv/bin/python ]; then
  echo "setup: creating .venv with $($PY --version)" >&2
  "$PY" -m venv .venv
fi
stamp=.venv/.realy-installed
want=$(sha256sum pyproject.toml | cut -d' ' -f1)
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  echo "setup: installing realy-suite and its dependencies into .venv" >&2
  .venv/bin/python -m pip install --quiet --upgrade pip
  .venv/bin/python -m pip install --quiet -e '.[all]'
  # MediaPipe's last release with the legacy FaceMesh and its bundled model; its runtime dependencies
  # are in the 'detect' extra (see pyproject.toml for why --no-deps)
  .venv/bin/python -m pip install --quiet --no-deps 'mediapipe==0.10.21'
  echo "$want" > "$stamp"
fi
# A real Blender binary for `blender -b -P realy_build/render.py` (the tests compare it with the bpy
# wheel): Debian's package when none is on PATH and apt-get can be used. REALY_NO_SYSTEM_BLENDER=1 skips.
if ! command -v blender >/dev/null 2>&1 && [ "${REALY_NO_SYSTEM_BLENDER:-0}" != 1 ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    echo "setup: installing Debian's blender and python3-numpy (for blender -b -P)" >&2
    if ! { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
          blender python3-numpy >/dev/null; }; then
      echo "setup: warning: could not install Debian's blender; the Blender-binary tests will be skipped" >&2
    fi
  else
    echo "setup: note: no blender binary on PATH; the Blender-binary tests will be skipped" >&2
  fi
fi
# An X server for the add-on's GUI test (tests/test_addon_gui.py runs Blender under xvfb-run): Debian's
# xvfb and xauth when xvfb-run is missing and apt-get can be used; without them that test skips.
if ! command -v xvfb-run >/dev/null 2>&1 && [ "${REALY_NO_SYSTEM_BLENDER:-0}" != 1 ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    echo "setup: installing Debian's xvfb and xauth (for the add-on's GUI test)" >&2
    if ! { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
          xvfb xauth >/dev/null; }; then
      echo "setup: warning: could not install xvfb; the add-on's GUI test will be skipped" >&2
    fi
  else
    echo "setup: note: no xvfb-run on PATH; the add-on's GUI test will be skipped" >&2
  fi
fi
# A real browser for the pipeline's HTML report test (tests/test_pipeline_report.py opens
# BENCH/report/index.html in headless chromium through playwright): Debian's chromium when missing.
if ! command -v chromium >/dev/null 2>&1 && [ "${REALY_NO_SYSTEM_BLENDER:-0}" != 1 ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    echo "setup: installing Debian's chromium (for the HTML report's browser test)" >&2
    if ! { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
          chromium >/dev/null; }; then
      echo "setup: warning: could not install chromium; the report's browser test will be skipped" >&2
    fi
  else
    echo "setup: note: no chromium on PATH; the report's browser test will be skipped" >&2
  fi
fi
