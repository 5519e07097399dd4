# shellcheck shell=bash
# Source this file (from any directory) to get the project environment:
#   source scripts/env.sh
# It activates .venv, sources the system ROS 2 Jazzy when present, and the colcon workspace.
# Run scripts/setup.sh first.

_tmaml_root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"

if [ ! -f "$_tmaml_root/.venv/bin/activate" ]; then
  echo "[env] no .venv in $_tmaml_root: run scripts/setup.sh first" >&2
  unset _tmaml_root
  return 1 2>/dev/null || exit 1
fi

# The ROS and colcon setup scripts read unset variables; do not let a caller's `set -u` trip.
case $- in *u*) _tmaml_nounset=1; set +u ;; *) _tmaml_nounset= ;; esac

if [ -f /opt/ros/jazzy/setup.bash ]; then
  _tmaml_system_ros=1
  # shellcheck disable=SC1091
  source /opt/ros/jazzy/setup.bash
else
  _tmaml_system_ros=
fi

# shellcheck disable=SC1091
source "$_tmaml_root/.venv/bin/activate"

if [ -f "$_tmaml_root/ros2_ws/install/setup.bash" ]; then
  # shellcheck disable=SC1091
  source "$_tmaml_root/ros2_ws/install/setup.bash"
else
  echo "[env] ros2_ws is not built: run scripts/setup.sh" >&2
fi

if [ -z "$_tmaml_system_ros" ]; then
  # pip-only: the venv is the ROS prefix, but it has no local_setup files, so colcon's
  # setup script drops it from the prefix paths. Put it back at the end.
  case ":${AMENT_PREFIX_PATH:-}:" in
    *":$VIRTUAL_ENV:"*) ;;
    *) export AMENT_PREFIX_PATH="${AMENT_PREFIX_PATH:+$AMENT_PREFIX_PATH:}$VIRTUAL_ENV" ;;
  esac
  case ":${CMAKE_PREFIX_PATH:-}:" in
    *":$VIRTUAL_ENV:"*) ;;
    *) export CMAKE_PREFIX_PATH="${CMAKE_PREFIX_PATH:+$CMAKE_PREFIX_PATH:}$VIRTUAL_ENV" ;;
  esac
fi

export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"

if [ -n "$_tmaml_nounset" ]; then set -u; fi
unset _tmaml_root _tmaml_system_ros _tmaml_nounset
