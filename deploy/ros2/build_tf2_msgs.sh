#!/usr/bin/env bash
# tf2_msgs (TFMessage only) built into a virtualenv that holds ROS 2's PyPI wheels (pomona[ros2]): PyPI has
# no tf2_msgs wheel, and /tf and /tf_static over DDS need its type support. The message definition is
# tf2_msgs' own (msg/TFMessage.msg), so its RIHS01 type hash is the real package's
# (tests/test_ros2_golden.py checks that). Needs cmake and a C/C++ compiler; about 15 s on 2 cores.
# Usage: deploy/ros2/build_tf2_msgs.sh [VENV]   (default .venv)
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
venv="$(cd "${1:-.venv}" && pwd)"
build="$(mktemp -d)"
trap 'rm -rf "$build"' EXIT
export PATH="$venv/bin:$PATH"
# The wheels' ament index is under the venv's prefix; CMake's ament macros find it only by this variable.
export AMENT_PREFIX_PATH="$venv"
cmake -S "$here/tf2_msgs" -B "$build" -DCMAKE_PREFIX_PATH="$venv" -DCMAKE_INSTALL_PREFIX="$venv" \
  -DPython3_EXECUTABLE="$venv/bin/python" -DBUILD_TESTING=OFF -DCMAKE_BUILD_TYPE=Release >"$build/cmake.log" 2>&1 \
  || { tail -40 "$build/cmake.log" >&2; exit 1; }
cmake --build "$build" -j "$(nproc)" >"$build/build.log" 2>&1 || { tail -40 "$build/build.log" >&2; exit 1; }
cmake --install "$build" >/dev/null
"$venv/bin/python" -c "from tf2_msgs.msg import TFMessage" && echo "tf2_msgs installed into $venv"
