#!/usr/bin/env bash
# Run the whole test suite (or a selection: extra arguments go to pytest, e.g.
# `scripts/test.sh -k lint`, or test files: `scripts/test.sh test/test_lint.py -q`) in the
# project's venv, isolated from other ROS traffic.
# Exits non-zero when a test fails and also when pytest collected no test at all.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"

"$ROOT/scripts/setup_venv.sh"

# DDS discovery stays on the loopback interface, in a domain of this run's own (1..100,
# derived from the PID unless the caller chose one); test/conftest.py additionally reserves
# a free domain per pytest session for the nodes the tests start.
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
export ROS_DOMAIN_ID="${ROS_DOMAIN_ID:-$(($$ % 100 + 1))}"
export MPLBACKEND=Agg

echo "test.sh: ROS_DOMAIN_ID=$ROS_DOMAIN_ID ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST" >&2

# The whole of test/ unless the arguments name tests themselves (given with test/ as well,
# pytest would run every module and the named ones on top).
targets=(test/)
for arg in "$@"; do
    [[ "$arg" == test/* || "$arg" == ./test/* ]] && targets=() && break
done
rc=0
"$ROOT/.venv/bin/python" -m pytest "${targets[@]}" --timeout=600 "$@" || rc=$?
if [[ $rc -eq 5 ]]; then
    echo "test.sh: error: pytest collected no tests (exit code 5)" >&2
    exit 1
fi
exit "$rc"
