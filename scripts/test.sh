#!/usr/bin/env bash
# Set up with the dev extras, then run the linter and the test suite: the whole suite, or
# with --quick the tests not marked slow (the edit-test loop; pyproject's `slow` marker).
set -euo pipefail
cd "$(dirname "$0")/.."
quick=0
if [ "${1:-}" = "--quick" ]; then
  quick=1
  shift
fi
scripts/setup.sh dev
.venv/bin/ruff check tio_data tests benchmarks scripts notebooks
if [ "$quick" = 1 ]; then
  exec .venv/bin/python -m pytest -q -m "not slow" "$@"
fi
exec .venv/bin/python -m pytest "$@"
