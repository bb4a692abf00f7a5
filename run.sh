#!/usr/bin/env bash
# FlowDrone's one entry point. On first use (or when pyproject.toml or the C kernel changes) it creates
# .venv and installs the project into it; then it runs what you asked:
#   ./run.sh fly [flowdrone fly options]   a simulated 30 s hover-gust flight (default controller)
#   ./run.sh test [pytest options]         lint (ruff), types of the core (mypy), then the test suite
#   ./run.sh <any flowdrone subcommand>    e.g. ./run.sh fly --help
set -euo pipefail
cd "$(dirname "$0")"
VENV=.venv
PY=${PYTHON:-python3}
# the install's inputs: the metadata and the C kernels that setup.py builds
stamp="$VENV/.installed-$(cat pyproject.toml setup.py flowdrone_app/sensing/_mast_net*.[ch] flowdrone_app/runtime/_log_format.c sim/_sim_kernel.c | sha256sum | cut -c1-16)"
if [ ! -f "$stamp" ]; then
  echo "run.sh: setting up $VENV (first run or pyproject.toml changed)..." >&2
  [ -x "$VENV/bin/python" ] || "$PY" -m venv "$VENV"
  "$VENV/bin/pip" install --quiet --disable-pip-version-check -e '.[dev]'
  rm -f "$VENV"/.installed-*
  touch "$stamp"
fi
case "${1:-}" in
  fly)
    shift
    exec "$VENV/bin/flowdrone" fly --backend sim --controller baseline --mission hover-gust "$@"
    ;;
  test)
    shift
    # the dashboard test runs under tmux and the live page in headless Chromium (Debian packages)
    if ! { command -v tmux && command -v chromium; } >/dev/null 2>&1 && command -v apt-get >/dev/null \
        && [ "$(id -u)" = 0 ]; then
      echo "run.sh: installing tmux and chromium for the UI tests..." >&2
      { apt-get install -y -qq tmux chromium || { apt-get update -qq && apt-get install -y -qq tmux chromium; }; } \
        >/dev/null 2>&1 || echo "run.sh: could not install tmux/chromium: those tests will be skipped" >&2
    fi
    # the Ray executor is an optional extra (pip install flowdrone[ray]); the tests run it on a local instance
    "$VENV/bin/python" -c "import ray" >/dev/null 2>&1 \
      || "$VENV/bin/pip" install --quiet --disable-pip-version-check -e '.[dev,ray]' \
      || echo "run.sh: could not install ray: the Ray executor test will be skipped" >&2
    # the house rules first: lint, format and the pure core's types (pyproject.toml configures each)
    "$VENV/bin/ruff" check --quiet .
    "$VENV/bin/ruff" format --check --quiet .
    "$VENV/bin/mypy" --no-error-summary
    exec "$VENV/bin/python" -m pytest "$@"
    ;;
  "")
    exec "$VENV/bin/flowdrone" --help
    ;;
  *)
    exec "$VENV/bin/flowdrone" "$@"
    ;;
esac
