#!/bin/sh
# Minimises each target's corpus (libFuzzer -merge=1: the smallest set of inputs with the same
# coverage), keeping the raw corpus in work/. Usage: fuzz/minimize.sh [targets...]
cd "$(dirname "$0")" || exit 1
BIN=target/x86_64-unknown-linux-gnu/release
for t in ${@:-obj ply glb json register}; do
  [ -d corpus/$t ] || continue
  mkdir -p work
  rm -rf work/$t && mv corpus/$t work/$t && mkdir -p corpus/$t
  nice -n 10 $BIN/$t -merge=1 -timeout=10 -rss_limit_mb=2048 corpus/$t work/$t > logs/$t.merge.log 2>&1
  echo "$t: $(ls work/$t | wc -l) → $(ls corpus/$t | wc -l) inputs, $(cat corpus/$t/* 2>/dev/null | wc -c) bytes"
done
