#!/usr/bin/env bash
# Run a command in the environment every node of the project needs: the venv (an ament prefix),
# the colcon install space, DDS kept on loopback, and a ROS_DOMAIN_ID of its own for this run.
# The domain id is held by an flock for the lifetime of the command, so parallel runs on one
# machine never share a domain; an exported ROS_DOMAIN_ID is held shared (below).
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
# DDS never leaves loopback (workplace rule).  The project's Fast DDS profile does it: UDPv4 on
# 127.0.0.1 only, no shared memory (discovery over the multicast group, on loopback), a 6 s
# participant lease and writer heartbeats every 0.1 s.  ROS_LOCALHOST_ONLY (and its successor
# ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST) must then be unset: under it rmw_fastrtps replaces the
# profile's transports with its own (shared memory plus UDP; see docs/graph.md).  With a profile of
# the caller's own, which this script cannot vouch for, or another RMW than Fast DDS,
# ROS_LOCALHOST_ONLY=1 confines DDS instead.
export RMW_IMPLEMENTATION="${RMW_IMPLEMENTATION:-rmw_fastrtps_cpp}"
PROFILE="$ROOT/src/piezo_bringup/config/fastdds_profile.xml"
[ -r "$PROFILE" ] || { echo "with-env: $PROFILE is missing" >&2; exit 2; }
if [ "$RMW_IMPLEMENTATION" = rmw_fastrtps_cpp ] \
   && { [ -z "${FASTRTPS_DEFAULT_PROFILES_FILE:-}" ] || [ "$FASTRTPS_DEFAULT_PROFILES_FILE" -ef "$PROFILE" ]; }; then
  export FASTRTPS_DEFAULT_PROFILES_FILE="$PROFILE"
  unset ROS_LOCALHOST_ONLY ROS_AUTOMATIC_DISCOVERY_RANGE ROS_STATIC_PEERS
else
  export ROS_LOCALHOST_ONLY=1
fi
export PIEZO_NUMBA_CACHE="$ROOT/build/numba-cache"
if [ -z "${ROS_DOMAIN_ID:-}" ]; then
  for id in $(seq 10 99 | shuf --random-source=<(yes "$$")); do
    exec {lockfd}>"/tmp/piezo-ros-domain-$id.lock"
    if flock -n "$lockfd"; then export ROS_DOMAIN_ID="$id" PIEZO_DOMAIN_HELD="$id"; break; fi
    exec {lockfd}>&-
  done
  [ -n "${ROS_DOMAIN_ID:-}" ] || { echo "with-env: no free ROS_DOMAIN_ID in 10..99" >&2; exit 2; }
elif [[ "$ROS_DOMAIN_ID" =~ ^[0-9]+$ ]] && [ "${PIEZO_DOMAIN_HELD:-}" != "$ROS_DOMAIN_ID" ]; then
  # A domain the caller chose (a graph and the piezo_ctl commands that attach to it): held shared
  # for the command's lifetime, so that every command of that domain runs on it together and no
  # run that picks a free one takes it meanwhile.  (Inside a run of this script it is held already.)
  exec {lockfd}>"/tmp/piezo-ros-domain-$ROS_DOMAIN_ID.lock"
  if flock -s -n "$lockfd"; then
    export PIEZO_DOMAIN_HELD="$ROS_DOMAIN_ID"
  else
    echo "with-env: ROS_DOMAIN_ID $ROS_DOMAIN_ID is in use by another run that picked it as its own (a test" \
      "session, say): its traffic and this command's will meet; choose another" >&2
  fi
fi
exec "$@"
