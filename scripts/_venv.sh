# Sourced by scripts/demo and scripts/test: make (or reuse) the project venv and install the project into it.
# UAVEDGE_VENV overrides the venv location; EXTRAS selects the pip extras to install; UAVEDGE_NO_SETUP=1 uses the
# python on PATH as it is.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
if [ "${UAVEDGE_NO_SETUP:-0}" = 1 ]; then  # use the python on PATH as it is (the tests run the scripts so)
    return 0
fi
VENV="${UAVEDGE_VENV:-$ROOT/.venv}"
PY="${PYTHON:-python3}"
if [ ! -x "$VENV/bin/python" ]; then
  echo ">> creating venv $VENV" >&2
  "$PY" -m venv "$VENV"
fi
stamp="$VENV/.uavedge-installed-$(cat "$ROOT/pyproject.toml" | sha256sum | cut -c1-16)-${EXTRAS}"
if [ ! -f "$stamp" ]; then
  echo ">> installing uavedge[$EXTRAS] into $VENV (first run: a few minutes)" >&2
  log="$VENV/install.log"
  if ! { "$VENV/bin/python" -m pip install -q --upgrade pip && "$VENV/bin/python" -m pip install -q -e "$ROOT[$EXTRAS]"; } >"$log" 2>&1; then
    tail -n 40 "$log" >&2
    echo ">> install failed; the whole log is $log" >&2
    exit 1
  fi
  touch "$stamp"
fi
export PATH="$VENV/bin:$PATH"
