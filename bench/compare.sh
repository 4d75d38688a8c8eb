#!/usr/bin/env bash
# Peer comparison: fr-core's kernels against Open3D / trimesh+embreex / numpy / scipy on the
# same inputs, in the same run, interleaved round-robin by the peers' harness
# (../shared/peers, see its README), then `fr register` against trimesh's nricp_amberg.
#
#   bench/compare.sh                 everything (~15 min on the 2-core machine)
#   ONLY="icp raycast" bench/compare.sh    some groups: icp tps raycast closest register
#   QUICK=1 bench/compare.sh         50k sizes only, TPS K<=100 (smoke test, ~2 min)
#   NO_BUILD=1 bench/compare.sh      use target/release/{fr,fr-kernel} as they are
#
# Outputs (not committed): target/bench/results/*.json (one per benchmark, the peers' format,
# fr rows are the `ext:fr*` externals), target/bench/results/summary.md (the peers' tables),
# target/bench/ratios.md (the ratio table that bench/RESULTS.md quotes).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
PEERS="${PEERS:-$(cd "$ROOT/../shared/peers" && pwd)}"
OUT="$ROOT/target/bench"
DATA="${DATA:-$OUT/data}"
RES="${RESULTS:-$OUT/results}"
ONLY="${ONLY:-icp tps raycast closest register}"
PY="$PEERS/venv/bin/python"
mkdir -p "$OUT/bin" "$DATA" "$RES"

# 1. The peers' Python environment (once; a few minutes).
if ! "$PY" -c "import open3d, trimesh, embreex, scipy" 2>/dev/null; then
  echo "== setting up the peers' venv ($PEERS/setup_env.sh)" >&2
  "$PEERS/setup_env.sh"
fi

# 2. fr's binaries, release; copied so that a rebuild during the run cannot swap them.
#    NO_BUILD=1: use the binaries already in target/release.
if [[ "${NO_BUILD:-0}" != 1 ]]; then (cd "$ROOT" && cargo build --release -p fr-cli -p fr-kernel); fi
cp "$ROOT/target/release/fr-kernel" "$ROOT/target/release/fr" "$OUT/bin/"
K="$OUT/bin/fr-kernel"

want() { [[ " $ONLY " == *" $1 "* ]]; }

# 3. Kernels through the peers' driver: it generates the data (seeded), runs the peers and fr
#    interleaved, and writes one JSON per benchmark.
SEL=""
for g in icp tps raycast closest; do want $g && SEL="$SEL $g"; done
if [[ -n "$SEL" ]]; then
  export EXTRA_ICP="--external fr=\"$K --threads {threads} icp {source} {target} --iters {iters} --max-dist {max_dist} --init {init}\""
  export EXTRA_TPS="--external fr=\"$K --threads {threads} tps {src_landmarks} {dst_landmarks} {points} --out {out}\" --external fr_f32=\"$K --threads {threads} tps {src_landmarks} {dst_landmarks} {points} --out {out}.f32.npy --f32 --compare-f64\""
  export EXTRA_RAY="--external fr=\"$K --threads {threads} --repeat 4 raycast {mesh} {origins} {directions} --both {both} --out {out}\""
  export EXTRA_CLOSEST="--external fr=\"$K --threads {threads} --repeat 4 closest {mesh} {query} --out {out}\""
  ARGS=()
  [[ "${QUICK:-0}" == 1 ]] && ARGS=(--quick)
  DATA="$DATA" RESULTS="$RES" ONLY="$SEL" "$PEERS/run_all.sh" "${ARGS[@]}"
fi

# 4. `fr register` ICT -> Lee Perry-Smith against trimesh.registration.nricp_amberg, same pair,
#    same surface-error measure.
if want register; then
  "$PY" "$ROOT/bench/register_vs_nricp.py" --fr "$OUT/bin/fr" --work "$OUT/register" > "$RES/register.json"
fi

# 5. The ratio table.
"$PY" "$ROOT/bench/ratios.py" "$RES" | tee "$OUT/ratios.md"
