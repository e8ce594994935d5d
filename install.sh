#!/usr/bin/env bash
# Install qgf into ./.venv with the locked versions (uv.lock), plus the system libraries that
# headless MuJoCo rendering needs. Safe to run again: it only does what is missing.
#
#   ./install.sh                  # finds Python 3.12 (QGF_PYTHON, python3.12 on PATH, or pyenv's 3.12.x)
#   QGF_PYTHON=/path/to/python3.12 ./install.sh
set -euo pipefail
cd "$(dirname "$0")"

say() { printf '\033[1m[install]\033[0m %s\n' "$*"; }

# 1. System libraries for offscreen rendering (EGL through Mesa; OSMesa as fallback).
# ffmpeg: the shared libraries torchcodec (lerobot's video decoder) loads; without them lerobot prints a
# long traceback and falls back to PyAV.
DEB_PKGS="libegl1 libegl-mesa0 libgl1-mesa-dri libopengl0 libosmesa6 ffmpeg"
missing=""
if command -v dpkg-query >/dev/null 2>&1; then
  for p in $DEB_PKGS; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing="$missing $p"
  done
fi
if [ -n "$missing" ]; then
  if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1; then
    say "installing rendering libraries:$missing"
    apt-get update -qq >/dev/null
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $missing >/dev/null
  else
    say "rendering needs these Debian packages; install them with: sudo apt-get install -y --no-install-recommends$missing"
  fi
fi

# 2. A Python 3.12 interpreter (lerobot 0.6.1 needs 3.12).
find_python() {
  if [ -n "${QGF_PYTHON:-}" ]; then echo "$QGF_PYTHON"; return; fi
  if command -v python3.12 >/dev/null 2>&1 && python3.12 -c 'import sys' >/dev/null 2>&1; then
    command -v python3.12; return
  fi
  if command -v pyenv >/dev/null 2>&1; then
    for v in $(pyenv versions --bare 2>/dev/null | grep -E '^3\.12(\.[0-9]+)?$' | sort -V -r); do
      p="$(pyenv root)/versions/$v/bin/python3.12"
      [ -x "$p" ] && { echo "$p"; return; }
    done
  fi
  for p in /usr/bin/python3.12 /usr/local/bin/python3.12; do [ -x "$p" ] && { echo "$p"; return; }; done
  return 1
}
PY="$(find_python)" || { echo "qgf needs Python 3.12: install it or set QGF_PYTHON=/path/to/python3.12" >&2; exit 1; }
"$PY" -c 'import sys; assert sys.version_info[:2] == (3, 12), sys.version' \
  || { echo "$PY is not Python 3.12; set QGF_PYTHON=/path/to/python3.12" >&2; exit 1; }
say "python: $PY"

# 3. uv (fast, reproducible installs from uv.lock).
if command -v uv >/dev/null 2>&1; then UV=uv
else
  if ! "$PY" -m uv --version >/dev/null 2>&1; then
    say "installing uv"
    "$PY" -m pip install -q --user uv 2>/dev/null || "$PY" -m pip install -q uv
  fi
  UV="$PY -m uv"
fi

# 4. The locked environment, with the test extra. Bytecode is compiled once here: where
# PYTHONDONTWRITEBYTECODE is set (as on these machines) Python never caches it itself, and every
# process would recompile torch, transformers and lerobot on start (measured: 17 s -> 7 s per import).
say "syncing .venv from uv.lock"
UV_PYTHON="$PY" $UV sync --frozen --extra test --quiet --compile-bytecode
say "done: $(.venv/bin/qgf --version)"
