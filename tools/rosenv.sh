#!/usr/bin/env bash
# Run a command with this project's ROS 2 networking defaults:
#   ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST (unless you set a range yourself),
#   a ROS_DOMAIN_ID (default 42 unless set), ROS_LOCALHOST_ONLY unset,
#   AMENT_PREFIX_PATH including the virtual environment, so ament_index finds the packages.
# Usage: tools/rosenv.sh VENV COMMAND [ARGS...]
set -euo pipefail
venv=$(cd "$1" && pwd); shift
export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
export ROS_DOMAIN_ID="${ROS_DOMAIN_ID:-42}"
unset ROS_LOCALHOST_ONLY
export AMENT_PREFIX_PATH="$venv${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}"
export PATH="$venv/bin:$PATH"
export MPLBACKEND="${MPLBACKEND:-Agg}"
exec "$@"
