#!/usr/bin/env bash
# Screenshot of the real fr-viewer window under Xvfb (software Vulkan, lavapipe).
# Usage: crates/fr-viewer/scripts/screenshot.sh REGISTRATION_DIR OUT.png [VIEWER_BIN] [SECONDS]
# Needs: xvfb xauth imagemagick libxcursor1 libxi6 libxkbcommon-x11-0 mesa-vulkan-drivers libvulkan1
set -euo pipefail
dir=${1:?registration folder}
out=${2:?output png}
bin=${3:-target/debug/fr-viewer}
wait_s=${4:-8}
. "$(dirname "${BASH_SOURCE[0]}")/xvfb.sh"
start_xvfb
viewer_pid=
cleanup() {
  [ -n "$viewer_pid" ] && kill "$viewer_pid" 2>/dev/null || true
  kill "$xvfb_pid" 2>/dev/null || true
}
trap cleanup EXIT
DISPLAY=$display WGPU_BACKEND=${WGPU_BACKEND:-vulkan} "$bin" "$dir" &
viewer_pid=$!
sleep "$wait_s"
DISPLAY=$display import -window root "$out"
echo "wrote $out"
