#!/usr/bin/env bash
# Creates .venv/ in the repository root with everything RF-Annotate needs:
# Debian packages (apt-get, when missing), the project and its PyPI dependencies, the
# ROS 2 Jazzy wheels, and rf_annotate_msgs built with rosidl into the venv prefix.
#
# Python packages come from the lock, scripts/lock/requirements-py<X.Y>.txt (exact versions
# with hashes: what CI tested; scripts/lock.sh refreshes it). RF_ANNOTATE_LATEST=1 installs
# instead the newest versions that setup.py's ranges allow (`make test-latest`).
# RF_ANNOTATE_VENV names another venv (default .venv in the repository).
# Idempotent: a finished set-up is recorded in <venv>/.rf_annotate_ready and skipped.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
venv=${RF_ANNOTATE_VENV:-$root/.venv}
latest=${RF_ANNOTATE_LATEST:-0}
stamp="$venv/.rf_annotate_ready"
python=${PYTHON:-python3}
pyver=$("$python" -c 'import sys; print("%d.%d" % sys.version_info[:2])')
lock="$root/scripts/lock/requirements-py$pyver.txt"
if [ "$latest" != 1 ] && [ ! -f "$lock" ]; then
  have=$(cd "$root/scripts/lock" && ls requirements-py*.txt | sed 's/requirements-py//; s/.txt//' | tr '\n' ' ')
  echo "[setup] ERROR: no lock for Python $pyver ($lock); locks exist for: $have" >&2
  echo "[setup] set PYTHON to one of those interpreters, or RF_ANNOTATE_LATEST=1 for an unlocked set-up" >&2
  exit 2
fi
# (an unlocked set-up is redone once a day, so that it follows upstream)
inputs_hash=$( { echo "latest=$latest python=$pyver"
  [ "$latest" = 1 ] && date +%F
  cat "$root/setup.py" "$root/scripts/setup_env.sh" "$root/scripts/requirements-ros.txt" \
    "$root"/msg_defs/msg/*.msg "$root"/msg_defs/srv/*.srv "$root/msg_defs/CMakeLists.txt" \
    "$root/msg_defs/package.xml"
  [ "$latest" = 1 ] || cat "$lock"; } | sha256sum | cut -c1-16)
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$inputs_hash" ]; then
  exit 0
fi

log() { printf '[setup] %s\n' "$*" >&2; }

debs=(libusb-1.0-0 libgomp1 libgl1 cmake g++ make iproute2 util-linux socat)
missing=()
for d in "${debs[@]}"; do
  dpkg-query -W -f='${Status}' "$d" 2>/dev/null | grep -q "install ok installed" || missing+=("$d")
done
# Debian's own python3 needs python3-venv for `python3 -m venv`.
"$python" -c 'import venv, ensurepip' 2>/dev/null || missing+=(python3-venv)
if [ ${#missing[@]} -gt 0 ]; then
  log "installing Debian packages: ${missing[*]}"
  if [ "$(id -u)" -ne 0 ]; then sudo=sudo; else sudo=; fi
  $sudo apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq --no-install-recommends "${missing[@]}"
fi

if [ ! -x "$venv/bin/python" ]; then
  log "creating $venv with $($python --version)"
  $python -m venv "$venv"
fi
vpy="$venv/bin/python"
# (grep drops the notices this machine's pip configuration prints for absent local indexes)
pipi() {
  "$vpy" -m pip install -q --disable-pip-version-check --no-input "$@" \
    2> >(grep -v 'is ignored: it is neither a file nor a directory' >&2)
}
if [ "$latest" = 1 ]; then
  log "installing the newest versions setup.py and requirements-ros.txt allow (no lock)"
  pipi --upgrade pip "setuptools<80" wheel uv
  pipi --upgrade --upgrade-strategy eager -r "$root/scripts/requirements-ros.txt" -e "$root[dev,fleet]"
else
  log "installing the locked packages ($(basename "$lock")): dependencies, ROS 2 Jazzy wheels, tools"
  pipi --require-hashes --no-deps -r "$lock"
  log "installing rf-annotate itself (editable, no dependencies: they are in the lock)"
  pipi --no-deps --no-build-isolation -e "$root"
  "$vpy" -m pip check >/dev/null || { "$vpy" -m pip check >&2; log "the lock is inconsistent"; exit 1; }
fi

# The ROS wheels were built in a manylinux container: point their cmake exports at this
# interpreter's headers and numpy instead.
pyinc=$("$vpy" -c 'import sysconfig; print(sysconfig.get_paths()["include"])')
npinc=$("$vpy" -c 'import numpy; print(numpy.get_include())')
{ grep -rl '/opt/python/cp3' "$venv/share" --include='*.cmake' 2>/dev/null || true; } | while read -r f; do
  sed -i -E "s#/opt/python/cp3[0-9]+-cp3[0-9]+/lib/python3\.[0-9]+/site-packages/numpy/(_core|core)/include#$npinc#g; s#/opt/python/cp3[0-9]+-cp3[0-9]+/include/python3\.[0-9]+#$pyinc#g" "$f"
done

log "building rf_annotate_msgs (rosidl) into the venv prefix"
build="$root/build/msg_defs-$(basename "$venv")"
rm -rf "$build"
mkdir -p "$build"
(
  cd "$build"
  export AMENT_PREFIX_PATH="$venv" CMAKE_PREFIX_PATH="$venv"
  cmake "$root/msg_defs" -DCMAKE_INSTALL_PREFIX="$venv" -DPython3_EXECUTABLE="$vpy" \
    -DBUILD_TESTING=OFF -DCMAKE_BUILD_TYPE=Release >cmake.log 2>&1 || { cat cmake.log >&2; exit 1; }
  make -j"$(nproc)" install >make.log 2>&1 || { tail -50 make.log >&2; exit 1; }
)
echo "$inputs_hash" >"$stamp"
log "ready: $venv"
