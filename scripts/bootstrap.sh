#!/usr/bin/env bash
# Create .venv with a Python >= 3.12 that really runs, then install femseg with its test extras.
# Used by the Makefile and by docker/Dockerfile, so both take the same steps.
set -euo pipefail
VENV=${VENV:-.venv}
STAMP="$VENV/.femseg-installed"

usable() {  # usable PYTHON -> 0 if it runs, is >= 3.12 and can create a venv
  "$1" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 12) else 1)' >/dev/null 2>&1 || return 1
  local tmp; tmp=$(mktemp -d)
  if "$1" -m venv "$tmp/v" >/dev/null 2>&1 && [ -x "$tmp/v/bin/python" ]; then rm -rf "$tmp"; return 0; fi
  rm -rf "$tmp"; return 1
}

find_python() {
  local c searched=()
  for c in ${FEMSEG_PYTHON:-} python3.13 python3.12 python3; do
    searched+=("$c")
    if command -v "$c" >/dev/null 2>&1 && usable "$c"; then echo "$c"; return 0; fi
  done
  local root=""
  if command -v pyenv >/dev/null 2>&1; then root=$(pyenv root 2>/dev/null || true); fi
  [ -n "$root" ] || root="${PYENV_ROOT:-$HOME/.pyenv}"
  for c in $(ls -d "$root"/versions/3.1[2-9]*/bin/python3.1[2-9] 2>/dev/null | sort -rV); do
    searched+=("$c")
    if usable "$c"; then echo "$c"; return 0; fi
  done
  {
    echo "femseg bootstrap: no usable Python >= 3.12 found (one that runs and can create a venv)."
    echo "Searched: ${searched[*]}"
    echo "Install one, e.g. 'pyenv install 3.12' or 'apt-get install python3.13 python3.13-venv',"
    echo "or point FEMSEG_PYTHON at an interpreter."
  } >&2
  return 1
}

if [ ! -x "$VENV/bin/python" ]; then
  PY=$(find_python)
  echo "femseg bootstrap: creating $VENV with $PY ($("$PY" --version 2>&1))"
  "$PY" -m venv "$VENV"
fi
# Re-install only when the project metadata changed since the last install.
if [ ! -f "$STAMP" ] || [ pyproject.toml -nt "$STAMP" ]; then
  "$VENV/bin/python" -m pip install --quiet --upgrade pip
  "$VENV/bin/python" -m pip install --quiet -e '.[test]'
  touch "$STAMP"
fi
