#!/usr/bin/env bash
# Throughput of 16 ICT -> Lee registrations: 16 sequential `fr register` runs, `fr batch --jobs 2`,
# and the same manifest on a local Ray cluster (fr.distributed, 2 CPUs). Run by hand:
#   bench/batch_throughput.sh [FR_BINARY] [PYTHON_WITH_FR_AND_RAY]
# Prints jobs/min of each and Ray's overhead over fr batch; per-job time and peak memory
# (max RSS) of one `fr register`.
set -euo pipefail
cd "$(dirname "$0")/.."
FR=${1:-target/release/fr}
PY=${2:-target/py-venv/bin/python}
W=$(mktemp -d)
A=$PWD/assets
{ echo "id,src,tgt,src_landmarks"; for i in $(seq -w 0 15); do echo "job$i,$A/ict_face/ict_face_neutral.obj,$A/lee_perry_smith/lee_perry_smith.obj,$A/ict_face/landmarks.json"; done; } > "$W/jobs.csv"
t0=$(date +%s.%N)
for i in $(seq -w 0 15); do
  "$FR" register --quiet --src "$A/ict_face/ict_face_neutral.obj" --tgt "$A/lee_perry_smith/lee_perry_smith.obj" --src-landmarks "$A/ict_face/landmarks.json" --out "$W/seq/job$i"
done
t1=$(date +%s.%N)
"$FR" batch --quiet --manifest "$W/jobs.csv" --out "$W/batch" --jobs 2
t2=$(date +%s.%N)
"$PY" - "$W" <<'PYEOF'
import sys, time, ray, fr.distributed
w = sys.argv[1]
ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
t = time.time(); fr.distributed.run(f"{w}/jobs.csv", f"{w}/ray", progress=False); dt = time.time() - t
open(f"{w}/ray_seconds", "w").write(str(dt))
PYEOF
/usr/bin/time -f "%e %M" -o "$W/one" "$FR" register --quiet --src "$A/ict_face/ict_face_neutral.obj" --tgt "$A/lee_perry_smith/lee_perry_smith.obj" --src-landmarks "$A/ict_face/landmarks.json" --out "$W/one_out" || true
python3 - "$W" "$t0" "$t1" "$t2" <<'PYEOF'
import sys
w, t0, t1, t2 = sys.argv[1], *map(float, sys.argv[2:])
seq, bat, ray = t1 - t0, t2 - t1, float(open(f"{w}/ray_seconds").read())
print(f"16 sequential fr register: {seq:.1f} s, {16*60/seq:.1f} jobs/min")
print(f"fr batch --jobs 2:         {bat:.1f} s, {16*60/bat:.1f} jobs/min")
print(f"Ray (2 CPUs, fr.distributed, ray.init excluded): {ray:.1f} s, {16*60/ray:.1f} jobs/min; overhead vs fr batch {100*(ray-bat)/bat:+.1f} %")
try:
    e, m = open(f"{w}/one").read().split()[-2:]
    print(f"one fr register: {float(e):.2f} s wall, peak RSS {int(m)/1024:.0f} MiB")
except Exception as ex:
    print("one fr register: /usr/bin/time not available", ex)
PYEOF
rm -rf "$W"
