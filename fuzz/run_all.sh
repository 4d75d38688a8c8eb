#!/bin/sh
# Runs each fuzz target for $1 seconds (default 660), one at a time, at low priority, one job each.
# Usage: fuzz/run_all.sh [seconds] [targets...]; logs in fuzz/logs/, crashes in fuzz/artifacts/;
# logs/summary.txt: one line per target (exit code, seconds, executions, exec/s, peak RSS, crash files).
cd "$(dirname "$0")" || exit 1
T=${1:-660}; shift
BIN=target/x86_64-unknown-linux-gnu/release
mkdir -p logs artifacts
for t in ${@:-obj ply glb json register}; do
  mkdir -p corpus/$t artifacts/$t
  seeds=""; [ -d seeds/$t ] && seeds=seeds/$t
  nice -n 10 $BIN/$t -max_total_time=$T -timeout=10 -rss_limit_mb=2048 -max_len=4096 -print_final_stats=1 \
    -artifact_prefix=artifacts/$t/ corpus/$t $seeds > logs/$t.log 2>&1
  rc=$?
  stats=$(grep -E '^stat::(number_of_executed_units|average_exec_per_sec|peak_rss_mb)' logs/$t.log | sed 's/^stat:://' | tr '\n' ' ')
  echo "$t exit $rc $T s $stats crashes $(ls artifacts/$t | wc -l)" >> logs/summary.txt
done
