#!/usr/bin/env bash
# Start-up time of the real fr-viewer window under Xvfb (software Vulkan, lavapipe): seconds
# from the process start to the first frame showing the registration being presented, as the
# viewer prints it with FR_VIEWER_TIME_TO_FIRST_FRAME=exit (it then closes). Prints every run
# and the median.
# Usage: crates/fr-viewer/scripts/startup.sh REGISTRATION_DIR [VIEWER_BIN] [RUNS]
# Needs: xvfb libxcursor1 libxi6 libxkbcommon-x11-0 mesa-vulkan-drivers libvulkan1
set -euo pipefail
dir=${1:?registration folder}
bin=${2:-target/release/fr-viewer}
runs=${3:-7}
. "$(dirname "${BASH_SOURCE[0]}")/xvfb.sh"
start_xvfb
trap 'kill "$xvfb_pid" 2>/dev/null || true' EXIT
times=()
for i in $(seq "$runs"); do
  line=$(DISPLAY=$display WGPU_BACKEND=${WGPU_BACKEND:-vulkan} FR_VIEWER_TIME_TO_FIRST_FRAME=exit timeout 60 "$bin" "$dir" 2>/dev/null | grep -m1 time_to_first_frame_s || true)
  t=$(echo "$line" | sed -E 's/.*"time_to_first_frame_s":([0-9.eE+-]+).*/\1/')
  [ -n "$t" ] || { echo "run $i: no first frame reported" >&2; exit 1; }
  echo "run $i: $t s"
  times+=("$t")
done
printf '%s\n' "${times[@]}" | sort -g | awk '{a[NR]=$1} END {m=(NR%2)?a[(NR+1)/2]:(a[NR/2]+a[NR/2+1])/2; printf "median time to first frame: %.3f s over %d runs\n", m, NR}'
