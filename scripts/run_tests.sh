#!/usr/bin/env bash
# The whole test suite: lint, types, then pytest (ROS process tests run inside `unshare -n`,
# loopback only, so no DDS traffic leaves the machine).
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
cd "$root"
venv=${RF_ANNOTATE_VENV:-$root/.venv}
export RF_ANNOTATE_VENV="$venv"
export AMENT_PREFIX_PATH="$venv${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}"
export RMW_IMPLEMENTATION=rmw_fastrtps_cpp ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
export FASTRTPS_DEFAULT_PROFILES_FILE="$root/rf_annotate_ros/config/fastdds_localhost.xml"
export MPLBACKEND=Agg PYTHONDONTWRITEBYTECODE=1
if [ -x scripts/build_ros.sh ]; then bash scripts/build_ros.sh; fi
echo '== ruff'; "$venv/bin/ruff" check rf_annotate_core rf_annotate_ros test benchmarks
echo '== mypy'; "$venv/bin/mypy"
echo '== pytest'
# DDS needs a private network namespace with only loopback (see docs); run pytest inside one.
if unshare -n true 2>/dev/null; then
  exec unshare -n sh -c 'ip link set lo up && exec "$0" -m pytest "$@"' "$venv/bin/python" -q test "$@"
fi
echo 'WARNING: unshare -n is not permitted here; ROS process tests will be skipped' >&2
exec "$venv/bin/python" -m pytest -q -m 'not ros' test "$@"
