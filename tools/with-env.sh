#!/usr/bin/env bash
# Run a command in the environment every node of the project needs: the venv (an ament prefix),
# the colcon install space, DDS kept on loopback, and a ROS_DOMAIN_ID of its own for this run.
# The domain id is held by an flock for the lifetime of the command, so parallel runs on one
# machine never share a domain.
set -eo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="$ROOT/.venv"
[ -f "$ROOT/install/local_setup.bash" ] || { echo "with-env: run 'make setup' first" >&2; exit 2; }
export AMENT_PREFIX_PATH="$VENV" CMAKE_PREFIX_PATH="$VENV"
unset COLCON_PREFIX_PATH
# shellcheck disable=SC1091
source "$ROOT/install/local_setup.bash"
export PATH="$VENV/bin:$PATH"
export VIRTUAL_ENV="$VENV"
# DDS never leaves loopback (workplace rule).
export ROS_LOCALHOST_ONLY=1
# A 6 s participant lease (instead of 20 s: a killed process leaves the graph in about 6 s) and
# writer heartbeats every 0.1 s (instead of 3 s).  Its UDP-only transport has no effect under
# ROS_LOCALHOST_ONLY=1: rmw_fastrtps then uses shared memory plus UDP on loopback (see the README).
export FASTRTPS_DEFAULT_PROFILES_FILE="${FASTRTPS_DEFAULT_PROFILES_FILE:-$ROOT/src/piezo_bringup/config/fastdds_profile.xml}"
export PIEZO_NUMBA_CACHE="$ROOT/build/numba-cache"
export RMW_IMPLEMENTATION="${RMW_IMPLEMENTATION:-rmw_fastrtps_cpp}"
if [ -z "${ROS_DOMAIN_ID:-}" ]; then
  for id in $(seq 10 99 | shuf --random-source=<(yes "$$")); do
    exec {lockfd}>"/tmp/piezo-ros-domain-$id.lock"
    if flock -n "$lockfd"; then export ROS_DOMAIN_ID="$id"; break; fi
    exec {lockfd}>&-
  done
  [ -n "${ROS_DOMAIN_ID:-}" ] || { echo "with-env: no free ROS_DOMAIN_ID in 10..99" >&2; exit 2; }
fi
exec "$@"
