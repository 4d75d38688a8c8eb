# Sourced by the viewer scripts (screenshot.sh, startup.sh). start_xvfb starts Xvfb on a free
# display, sets $display and $xvfb_pid, and waits up to 5 s for its socket.
start_xvfb() {
  local n=$((100 + RANDOM % 400))
  # A display nobody uses (an Xvfb killed hard leaves its lock file and socket behind).
  while [ -e "/tmp/.X$n-lock" ] || [ -e "/tmp/.X11-unix/X$n" ]; do n=$((n + 1)); done
  display=:$n
  Xvfb "$display" -screen 0 1280x800x24 -nolisten tcp &
  xvfb_pid=$!
  for _ in $(seq 50); do [ -e "/tmp/.X11-unix/X$n" ] && break; sleep 0.1; done
}
