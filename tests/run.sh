#!/usr/bin/env bash
# The test command (README "Test it"): install what the tests need (Debian rt-tests,
# mesa-vulkan-drivers and chromium when root, PyPI cyclonedds, mcap, mcap-ros2-support, rosbags,
# nibabel, npm @foxglove/ws-protocol, protobufjs, ws, playwright-core),
# run every test, then list the tests that could not run here — cargo test hides a passing
# test's stderr, so a skip must not read as "ok". `.ci/run` calls this with INCISE_REQUIRE_ALL=1,
# which turns every such skip into a failure.
set -uo pipefail
cd "$(dirname "$0")/.."
skipped="${CARGO_TARGET_DIR:-target}/tmp/incise-skipped.txt"
rm -f "$skipped"
# cyclictest (Debian rt-tests) for the baseline half of `incise bench loop`; the test that runs
# it prints why it skips that half when it cannot be installed
if ! command -v cyclictest >/dev/null 2>&1 && [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
  apt-get install -y -q rt-tests >/dev/null 2>&1 ||
    { apt-get update -q >/dev/null 2>&1 && apt-get install -y -q rt-tests >/dev/null 2>&1; } ||
    echo "note: could not install rt-tests (cyclictest)"
fi
# Eclipse Cyclone DDS for the ROS 2 interop tests (the device side, independent of RustDDS)
python3 -c "import cyclonedds" 2>/dev/null || python3 -m pip install -q cyclonedds ||
  echo "note: could not install cyclonedds: the interop test will print that it skipped"
# independent MCAP readers/writers for the bag interop test
python3 -c "import mcap, mcap_ros2, rosbags" 2>/dev/null ||
  python3 -m pip install -q mcap mcap-ros2-support rosbags ||
  echo "note: could not install mcap / mcap-ros2-support / rosbags: the bag interop test will print that it skipped"
# nibabel (and numpy) as the independent reference of the volume import test
python3 -c "import nibabel" 2>/dev/null || python3 -m pip install -q nibabel ||
  echo "note: could not install nibabel: the volume import test will print that it skipped"
# the live view's independent peers: the Foxglove WebSocket client, protobufjs and playwright-core
# from npm (pinned by tests/interop/node/package-lock.json), Debian's chromium for the page
if command -v npm >/dev/null 2>&1 && [ ! -d tests/interop/node/node_modules/@foxglove/ws-protocol ]; then
  (cd tests/interop/node && npm ci --no-audit --no-fund --silent) ||
    echo "note: could not install the npm packages of tests/interop/node: the view tests will print that they skipped"
fi
if [ ! -x /usr/bin/chromium ] && [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
  apt-get install -y -q chromium >/dev/null 2>&1 ||
    { apt-get update -q >/dev/null 2>&1 && apt-get install -y -q chromium >/dev/null 2>&1; } ||
    echo "note: could not install chromium: the page test will print that it skipped"
fi
# Mesa's lavapipe, a Vulkan adapter on the CPU, for the GPU paths (incise render, the collision
# between parts on wgpu); with it present a test that finds no adapter fails instead of skipping
if [ ! -e /usr/share/vulkan/icd.d/lvp_icd.x86_64.json ] && [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
  apt-get install -y -q mesa-vulkan-drivers >/dev/null 2>&1 ||
    { apt-get update -q >/dev/null 2>&1 && apt-get install -y -q mesa-vulkan-drivers >/dev/null 2>&1; } ||
    echo "note: could not install mesa-vulkan-drivers: the GPU tests will print that they skipped"
fi
if ls /usr/share/vulkan/icd.d/*.json >/dev/null 2>&1; then
  export INCISE_REQUIRE_GPU=1
fi
cargo test --workspace "$@"
status=$?
if [ -s "$skipped" ]; then
  echo
  echo "NOT RUN here ($(sort -u "$skipped" | wc -l)): these tests passed as \"ok\" without running:"
  sort -u "$skipped" | sed 's/^/  - /'
fi
exit $status
