#!/usr/bin/env bash
# Builds the ament_python package rf_annotate_ros with colcon into install/ (isolated layout:
# install/rf_annotate_ros/lib/rf_annotate_ros/<node>, what `ros2 run` and the launch file use).
#
# rf_annotate_msgs comes from the prefix (scripts/setup_env.sh builds it into .venv); pass
# --with-msgs to build msg_defs as well. Where the prefix has no tf2_msgs (a ROS installed
# from PyPI), a tf2_msgs package holding only TFMessage is generated under build/ and built
# too, so that /tf_static can be published and subscribed to; on a robot the real one is used.
# The install links to the sources (--symlink-install), so edits need no rebuild; the build
# runs again only when the package files or the set of source files change (the hash is
# kept in install/), or with --force.
#
# Usage: scripts/build_ros.sh [--with-msgs] [--force]
# Environment: RF_ANNOTATE_VENV (default .venv in the repository), RF_ANNOTATE_INSTALL (default
# install/ in the repository), COLCON_JOBS (default 2).
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
venv=${RF_ANNOTATE_VENV:-$root/.venv}
install=${RF_ANNOTATE_INSTALL:-$root/install}
build="$root/build/colcon-$(basename "$install")"
with_msgs=0
force=0
for arg in "$@"; do
  case "$arg" in
    --with-msgs) with_msgs=1 ;;
    --force) force=1 ;;
    -h|--help) sed -n '2,14p' "$0"; exit 0 ;;
    *) echo "build_ros.sh: unknown argument $arg (use --with-msgs, --force)" >&2; exit 2 ;;
  esac
done
log() { printf '[build_ros] %s\n' "$*" >&2; }

if [ ! -x "$venv/bin/python" ]; then
  log "no Python environment at $venv: run scripts/setup_env.sh first"
  exit 1
fi
export PATH="$venv/bin:$PATH"
export AMENT_PREFIX_PATH="$venv${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}"
export CMAKE_PREFIX_PATH="$venv${CMAKE_PREFIX_PATH:+:$CMAKE_PREFIX_PATH}"
export PYTHONWARNINGS=ignore

paths=("$root")
[ "$with_msgs" = 1 ] && paths+=("$root/msg_defs")
if ! "$venv/bin/python" -c 'import tf2_msgs.msg' 2>/dev/null; then
  shim="$root/build/tf2_msgs_shim"
  mkdir -p "$shim/msg"
  cat >"$shim/package.xml" <<'XML'
<?xml version="1.0"?>
<package format="3">
  <name>tf2_msgs</name>
  <version>0.36.0</version>
  <description>TFMessage only, for ROS installations that lack tf2_msgs.</description>
  <maintainer email="dev@rf-annotate.org">RF-Annotate developers</maintainer>
  <license>BSD-3-Clause</license>
  <buildtool_depend>ament_cmake</buildtool_depend>
  <buildtool_depend>rosidl_default_generators</buildtool_depend>
  <depend>geometry_msgs</depend>
  <exec_depend>rosidl_default_runtime</exec_depend>
  <member_of_group>rosidl_interface_packages</member_of_group>
  <export><build_type>ament_cmake</build_type></export>
</package>
XML
  cat >"$shim/CMakeLists.txt" <<'CMAKE'
cmake_minimum_required(VERSION 3.16)
project(tf2_msgs)
find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(geometry_msgs REQUIRED)
rosidl_generate_interfaces(${PROJECT_NAME} msg/TFMessage.msg DEPENDENCIES geometry_msgs)
ament_export_dependencies(rosidl_default_runtime)
ament_package()
CMAKE
  printf 'geometry_msgs/TransformStamped[] transforms\n' >"$shim/msg/TFMessage.msg"
  paths+=("$shim")
fi

inputs_hash=$(
  cd "$root"
  {
    printf '%s\n' "${paths[@]}" "$venv"
    cat scripts/build_ros.sh setup.py setup.cfg package.xml resource/*
    find rf_annotate_core rf_annotate_ros msg_defs -type f \( -name '*.py' -o -name '*.yaml' \
      -o -name '*.xml' -o -name '*.msg' -o -name '*.srv' -o -name '*.txt' \) | LC_ALL=C sort
  } | sha256sum | cut -c1-16
)
stamp="$install/.rf_annotate_build"
if [ "$force" = 0 ] && [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$inputs_hash" ] \
    && [ -x "$install/rf_annotate_ros/lib/rf_annotate_ros/matcher" ]; then
  exit 0
fi

log "colcon build: ${paths[*]}"
cd "$root"
# A build starts clean: symlinks left by an interrupted or older build make ament's symlink
# install fail with "File exists".
rm -rf "$install" "$build"
colcon --log-base "$root/build/colcon_log" build --paths "${paths[@]}" \
  --build-base "$build" --install-base "$install" --symlink-install \
  --parallel-workers "${COLCON_JOBS:-2}" --event-handlers console_direct- \
  --cmake-args -DBUILD_TESTING=OFF -DCMAKE_BUILD_TYPE=Release \
  -DPython3_EXECUTABLE="$venv/bin/python" >"$root/build/colcon_build.log" 2>&1 || {
  tail -60 "$root/build/colcon_build.log" >&2
  log "colcon build failed (full log: build/colcon_build.log)"
  exit 1
}
for exe in rfid_reader camera_pose_bridge instance_registrar matcher; do
  if [ ! -x "$install/rf_annotate_ros/lib/rf_annotate_ros/$exe" ]; then
    log "missing executable install/rf_annotate_ros/lib/rf_annotate_ros/$exe"
    exit 1
  fi
done
echo "$inputs_hash" >"$stamp"
log "ready: $install (source $install/setup.bash, then append $venv to AMENT_PREFIX_PATH)"
