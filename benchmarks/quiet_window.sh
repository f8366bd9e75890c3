#!/usr/bin/env bash
# The train-step and end-to-end figures of the convolution backends in one quiet window (≤ 12 min on
# 2 cores with nothing else running):
#   1. benchmarks/train_step.py: paper and CPU-preset configs × conv backend (xla, onednn) ×
#      compute dtype (float32, bfloat16), one process, the fp32 matmul measured in the same run;
#   2. benchmarks/end_to_end.py: the CPU preset's inline loop (env steps/s) on xla/float32,
#      onednn/float32 and onednn/bfloat16;
# then a compact table and the targets, met or not (paper step ≤ 2 s, utilisation ≥ 0.5,
# oneDNN bf16 ≥ 1.7× oneDNN fp32; CPU-preset step ≤ 0.06 s). Outputs under OUT_DIR: train_step.json,
# end_to_end.json, *.log, meta.json.
#
#   benchmarks/quiet_window.sh OUT_DIR                            # the real run
#   QUIET_WINDOW_SMOKE=1 benchmarks/quiet_window.sh OUT_DIR       # tiny settings: does it run?
#   PYTHON=/path/to/python benchmarks/quiet_window.sh OUT_DIR     # default: .venv/bin/python
set -euo pipefail
if [[ $# -ne 1 ]]; then
  echo "usage: $0 OUT_DIR" >&2
  exit 2
fi
cd "$(dirname "$0")/.."
out=$(mkdir -p "$1" && cd "$1" && pwd)
python=${PYTHON:-.venv/bin/python}
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"    # this checkout's package and experiments
if [[ -n "${QUIET_WINDOW_SMOKE:-}" ]]; then
  train_args=(--configs cpu --steps 1)
  e2e_args=(--steps 4 --warmup 16 --chunk 2 --conv xla/float32,onednn/float32)
else
  # paper: ~4 × (compile + 6 steps of 2-6 s); cpu: ~4 × (compile + 6 short steps)
  train_args=(--configs paper,cpu --steps 5)
  # ~1 min a row: compile, 40 random steps, 100 timed steps (10 chunks of 10), final evaluation
  e2e_args=(--steps 100 --warmup 40 --chunk 10 --conv xla/float32,onednn/float32,onednn/bfloat16)
fi

rm -f "$out/train_step.json" "$out/end_to_end.json"
"$python" - "$out/meta.json" <<'EOF'
import json, os, subprocess, sys, time
from jax_interp_drive.ops import onednn
if not onednn.available():          # builds the extension now (first use), outside the timed runs
    sys.exit(f"{onednn.status()}: the oneDNN rows cannot run (pip install -e '.[onednn]')")
load = os.getloadavg()
meta = dict(start=time.strftime("%Y-%m-%d %H:%M:%S"), commit=subprocess.run(
    ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip(),
    dirty=bool(subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                              capture_output=True, text=True).stdout.strip()),
    cpu=next((l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name")), "?"),
    cores=os.cpu_count(), load_average_at_start=load, onednn=onednn.status())
json.dump(meta, open(sys.argv[1], "w"), indent=2)
print(f"quiet window at {meta['commit']}{' (dirty)' if meta['dirty'] else ''}, {meta['cpu']}, "
      f"{meta['cores']} cores, load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
if load[0] > 0.5:
    print("WARNING: the machine is not idle (1-min load average > 0.5): the figures will not be quiet ones")
EOF

start=$SECONDS
timeout 420 "$python" benchmarks/train_step.py "${train_args[@]}" --backends xla,onednn \
  --json "$out/train_step.json" 2>&1 | tee "$out/train_step.log" || echo "train_step.py failed or ran past 420 s"
echo "train_step.py: $((SECONDS - start)) s"
start=$SECONDS
timeout 300 "$python" benchmarks/end_to_end.py --backend inline "${e2e_args[@]}" \
  --json "$out/end_to_end.json" 2>&1 | tee "$out/end_to_end.log" | grep -v -e '^{' -e '^env steps' \
  || echo "end_to_end.py failed or ran past 300 s"
echo "end_to_end.py: $((SECONDS - start)) s"

"$python" - "$out" <<'EOF'
import json, os, sys
out = sys.argv[1]
steps, e2e = ({"configs": {}, "rows": []} | (json.load(open(path)) if os.path.exists(path) else {})
              for path in (os.path.join(out, name) for name in ("train_step.json", "end_to_end.json")))
print(f"\n{steps.get('device', '(no train_step.json)')}, jax {steps.get('jax')}; {steps.get('onednn')}; "
      f"load average at the end {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
print(f"{'config':<6} {'backend/dtype':<16} {'s/step':>8} {'compile':>7} {'GFLOP/s':>8} {'mm GFLOP/s':>10} "
      f"{'util':>5} {'bf16 x':>6} {'vs xla':>6}")
for name, config in steps["configs"].items():
    for key, run in config["runs"].items():
        bf16 = f"{run['bf16_speedup']:6.2f}" if run["compute_dtype"] == "bfloat16" else " " * 6
        print(f"{name:<6} {key:<16} {run['seconds_per_step']:8.3f} {run['compile_seconds']:7.1f} "
              f"{run['gflops_per_second']:8.1f} {config['matmul_gflops_per_second']:10.1f} "
              f"{run['utilisation']:5.2f} {bf16} {run['onednn_speedup']:6.2f}")
print(f"\n{'end to end (inline)':<20} {'env steps/s':>11} {'median':>7} {'sample':>7} {'train':>6} "
      f"{'env':>5} {'act':>5}")
for row in e2e["rows"]:
    split = row["split_fraction"]
    print(f"{row['conv_backend'] + '/' + row['compute_dtype']:<20} {row['loop_steps_per_s']:11.2f} "
          f"{row['loop_steps_per_s_median']:7.2f} {split['sample']:7.3f} {split['train']:6.2f} "
          f"{split['env']:5.2f} {split['act']:5.2f}")
runs = {name: config["runs"] for name, config in steps["configs"].items()}
targets = []
if "onednn/float32" in runs.get("paper", {}):
    paper = runs["paper"]
    best = min(paper.values(), key=lambda run: run["seconds_per_step"])
    targets += [(f"paper step ≤ 2 s (best {best['conv_backend']}/{best['compute_dtype']})",
                 best["seconds_per_step"], best["seconds_per_step"] <= 2.0),
                ("paper utilisation ≥ 0.5 (best run)", best["utilisation"], best["utilisation"] >= 0.5),
                ("paper onednn bf16 ≥ 1.7× onednn fp32", paper["onednn/bfloat16"]["bf16_speedup"],
                 paper["onednn/bfloat16"]["bf16_speedup"] >= 1.7)]
if "onednn/float32" in runs.get("cpu", {}):
    fastest = min(runs["cpu"].values(), key=lambda run: run["seconds_per_step"])
    targets.append((f"cpu step ≤ 0.06 s (best {fastest['conv_backend']}/{fastest['compute_dtype']})",
                    fastest["seconds_per_step"], fastest["seconds_per_step"] <= 0.06))
for text, value, ok in targets:
    print(f"{'met' if ok else 'NOT met':>7}  {text}: {value:.3f}")
EOF
