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
# fr batch --jobs 2 and Ray (2 CPUs), alternated ROUNDS times (default 2) so that changes in the
# machine's load hit both alike; ray.init is outside the timed part.
"$PY" - "$W" "$FR" "${ROUNDS:-2}" <<'PYEOF'
import json, subprocess, sys, time, ray, fr.distributed
w, fr_bin, rounds = sys.argv[1], sys.argv[2], int(sys.argv[3])
ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
res = {"batch": [], "ray": []}
for r in range(rounds):
    t = time.time()
    subprocess.run([fr_bin, "batch", "--quiet", "--manifest", f"{w}/jobs.csv", "--out", f"{w}/batch{r}", "--jobs", "2"], check=True)
    res["batch"].append(time.time() - t)
    t = time.time()
    rep = fr.distributed.run(f"{w}/jobs.csv", f"{w}/ray{r}", progress=False)
    res["ray"].append(time.time() - t)
    assert rep["ok"] == 16, rep
    jb = [json.loads(l)["seconds"] for l in open(f"{w}/batch{r}/batch.jsonl")]
    jr = [x["seconds"] for x in rep["records"]]
    print(f"round {r}: fr batch {res['batch'][-1]:.1f} s (mean job {sum(jb)/16:.2f} s), Ray {res['ray'][-1]:.1f} s (mean job {sum(jr)/16:.2f} s)")
json.dump(res, open(f"{w}/times.json", "w"))
PYEOF
/usr/bin/time -f "%e %M" -o "$W/one" "$FR" register --quiet --src "$A/ict_face/ict_face_neutral.obj" --tgt "$A/lee_perry_smith/lee_perry_smith.obj" --src-landmarks "$A/ict_face/landmarks.json" --out "$W/one_out" || true
python3 - "$W" "$t0" "$t1" <<'PYEOF'
import json, sys
w, t0, t1 = sys.argv[1], *map(float, sys.argv[2:])
seq = t1 - t0
times = json.load(open(f"{w}/times.json"))
print(f"16 sequential fr register: {seq:.1f} s, {16*60/seq:.1f} jobs/min")
for b, r in zip(times["batch"], times["ray"]):
    print(f"fr batch --jobs 2: {b:.1f} s, {16*60/b:.1f} jobs/min | Ray (2 CPUs): {r:.1f} s, {16*60/r:.1f} jobs/min | Ray overhead {100*(r-b)/b:+.1f} %")
try:
    e, m = open(f"{w}/one").read().split()[-2:]
    print(f"one fr register: {float(e):.2f} s wall, peak RSS {int(m)/1024:.0f} MiB")
except Exception as ex:
    print("one fr register: /usr/bin/time not available", ex)
PYEOF
rm -rf "$W"
