#!/usr/bin/env bash
# One GPU session, end to end, inside a single 10-minute call on a fresh machine with this repository
# copied in: set up Python, check the torch core on cuda, time the env and the learner, time a slice of
# paper-scale split coverage phase 1 and extrapolate the paper's budgets. Every step is time-boxed
# (`timeout`), its output teed into the record folder, and a failing step does not stop the next one.
#
#   benchmarks/gpu_session.sh [--out DIR] [--bundle DIR] [--device cuda] [--python PY] [--wheels DIR] [--dry-run]
#
#   --out DIR     record folder (default docs/results/gpu/<UTC date>)
#   --bundle DIR  also pack the record as DIR/gpu_session.tar.gz and copy summary.md there (the device
#                 tool brings back at most 8 files from $OUT: use --out /tmp/gpu_session --bundle "$OUT")
#   --device D    the torch device (default cuda)
#   --python PY   the interpreter (default python3). If it imports torch it is used as it is (the
#                 repository goes on PYTHONPATH: no install needed); else a venv (/tmp/gpu-venv) is made
#                 with `python3 -m venv`, torch==2.13.0 and `pip install -e .` (needs a registry).
#   --wheels DIR  wheels to install first with `pip install --no-index --no-deps --target` (for a
#                 machine without a registry: gymnasium, stable-baselines3, ...; docs/paper_scale.md)
#   --dry-run     tiny sizes on --device cpu (a check of this script, ~2-3 min on a laptop CPU)
#
# Budget (real run, seconds): setup 60, tests 90, env table 140, train_throughput 70, device rollout 70,
# slice 160, zoo.train 60: at most 650 if every step runs into its limit, ~500 as planned. Outputs:
# machine.txt, setup.log, tests.log, env_throughput.{md,json}, train_throughput.log,
# device_train_throughput.{log,json}, slice_*.{log,json}, zoo_train.log, steps.tsv (step, exit status,
# seconds), summary.md.
set -u -o pipefail

REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
OUT_DIR="$REPO/docs/results/gpu/$(date -u +%Y-%m-%d)"
DEVICE=cuda
PY=python3
WHEELS=""
BUNDLE=""
DRY=0
while [ $# -gt 0 ]; do
  case "$1" in
    --out) OUT_DIR="$2"; shift 2 ;;
    --device) DEVICE="$2"; shift 2 ;;
    --python) PY="$2"; shift 2 ;;
    --wheels) WHEELS="$2"; shift 2 ;;
    --bundle) BUNDLE="$2"; shift 2 ;;
    --dry-run) DRY=1; shift ;;
    -h|--help) sed -n '2,24p' "$0"; exit 0 ;;
    *) echo "error: unknown argument $1 (see --help)" >&2; exit 2 ;;
  esac
done
if [ "$DRY" = 1 ] && [ "$DEVICE" = cuda ]; then DEVICE=cpu; fi
mkdir -p "$OUT_DIR" || exit 2
OUT_DIR="$(cd "$OUT_DIR" && pwd)"
cd "$REPO" || exit 2
export PYTHONUNBUFFERED=1 MPLBACKEND=Agg
START=$(date +%s)
printf 'step\texit\tseconds\n' > "$OUT_DIR/steps.tsv"

# run NAME LIMIT LOG COMMAND...: time-boxed, teed, recorded; never aborts the session.
run() {
  local name="$1" limit="$2" log="$3"; shift 3
  local t0=$(date +%s)
  echo "== $name (limit ${limit}s): $*" | tee -a "$OUT_DIR/$log"
  timeout --kill-after=10 "$limit" "$@" 2>&1 | tee -a "$OUT_DIR/$log"
  local status=${PIPESTATUS[0]}
  local t1=$(date +%s)
  printf '%s\t%s\t%s\n' "$name" "$status" "$((t1 - t0))" >> "$OUT_DIR/steps.tsv"
  echo "== $name: exit $status after $((t1 - t0)) s (total $((t1 - START)) s)" | tee -a "$OUT_DIR/$log"
  return 0
}

# ------------------------------------------------------------------------------------------- setup
{
  echo "# machine"; date -u; uname -a; echo "repository: $REPO ($(git -C "$REPO" rev-parse --short HEAD 2>/dev/null || echo 'no git'))"
  echo "device: $DEVICE; dry run: $DRY"
  command -v nvidia-smi >/dev/null && nvidia-smi || echo "nvidia-smi: not found"
  nproc; free -g 2>/dev/null | head -2
} > "$OUT_DIR/machine.txt" 2>&1

setup() {
  if "$PY" -c "import torch" 2>/dev/null; then
    echo "using $PY as it is: it imports torch"
  else
    echo "$PY does not import torch: making /tmp/gpu-venv with torch==2.13.0 and the project (needs a registry)"
    python3 -m venv /tmp/gpu-venv || return 1
    PY=/tmp/gpu-venv/bin/python
    "$PY" -m pip install -q torch==2.13.0 || return 1
    "$PY" -m pip install -q -e "$REPO" || return 1
  fi
  if [ -n "$WHEELS" ]; then
    "$PY" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site \
      "$WHEELS"/*.whl || return 1
    export PYTHONPATH="/tmp/site${PYTHONPATH:+:$PYTHONPATH}"
  fi
  export PYTHONPATH="$REPO${PYTHONPATH:+:$PYTHONPATH}"
  if ! "$PY" -c "import gymnasium, stable_baselines3, yaml, pytest" 2>/dev/null; then
    echo "the core's dependencies are missing (gymnasium, stable_baselines3, pyyaml, pytest): trying pip install -e ."
    "$PY" -m pip install -q -e "$REPO" || return 1
  fi
}
t0=$(date +%s)
setup > "$OUT_DIR/setup.log" 2>&1
status=$?
printf 'setup\t%s\t%s\n' "$status" "$(($(date +%s) - t0))" >> "$OUT_DIR/steps.tsv"
cat "$OUT_DIR/setup.log"
"$PY" - >> "$OUT_DIR/machine.txt" 2>&1 <<'EOF'
import platform, torch
print("python", platform.python_version(), "torch", torch.__version__, "cuda", torch.version.cuda,
      "available", torch.cuda.is_available())
if torch.cuda.is_available():
    p = torch.cuda.get_device_properties(0)
    print("gpu", p.name, f"{p.total_memory / 2**30:.0f} GiB", p.multi_processor_count, "SMs")
for name in ("numpy", "gymnasium", "stable_baselines3", "rl_zoo3", "optuna"):
    try:
        module = __import__(name)
        print(name, getattr(module, "__version__", "?"))
    except Exception as error:
        print(name, "missing:", type(error).__name__)
EOF
cat "$OUT_DIR/machine.txt"
if [ "$status" != 0 ]; then
  echo "setup failed (setup.log): nothing else can run" | tee "$OUT_DIR/summary.md"
  exit 1
fi

# ------------------------------------------------------------------------------------------- steps
if [ "$DRY" = 1 ]; then
  WORLDS=16,64; SECONDS_PER=0.3; ENV_EXTRA=(--mini --task coverage,path_planning); LIMIT_TABLE=120
  TT=(--env AdvComm/CoverageMini-v0 --n-envs 2 --n-steps 8 --batch-size 8 --n-epochs 1 --iterations 1
      --recipes paper --phases cooperative)
  SLICE_ENV=AdvComm/SplitCoverageMini-v0; SLICE_WIDE=(--n-envs 32 --n-steps 8); SLICE_ITER=1
  DT=(--env AdvComm/CoverageMini-v0 --worlds 4,16 --net tiny --n-steps 4 --n-epochs 1 --rounds 1)
else
  WORLDS=256,1024,4096; SECONDS_PER=1.0; ENV_EXTRA=(); LIMIT_TABLE=140
  TT=(--n-steps 312 --batch-size 1000 --iterations 1 --recipes paper --phases cooperative,self_interested)
  DT=(--worlds 256,1024,4096 --net paper --n-steps 16 --rounds 2)
  SLICE_ENV=AdvComm/SplitCoverage-v0; SLICE_WIDE=(--n-envs 250 --n-steps 20); SLICE_ITER=2
fi

# 1. the exact-equality test, cpu and (where present) cuda parametrisations
run tests 90 tests.log "$PY" -m pytest -q -rs "$REPO/tests/test_torch_world.py"

# 2. env throughput, torch core on the device vs the numpy core, with the network's inference in fp32 and bf16
run env_throughput "$LIMIT_TABLE" env_throughput.log "$PY" "$REPO/benchmarks/env_device_throughput.py" \
  --device "$DEVICE" --worlds "$WORLDS" --seconds "$SECONDS_PER" --rounds 2 --policy --autocast bf16 \
  "${ENV_EXTRA[@]}" --json "$OUT_DIR/env_throughput.json"
grep '^|' "$OUT_DIR/env_throughput.log" > "$OUT_DIR/env_throughput.md" || true

# 3. the learner's end-to-end throughput against its compute floor (its own flags; the numpy env)
run train_throughput 70 train_throughput.log "$PY" "$REPO/benchmarks/train_throughput.py" --device "$DEVICE" "${TT[@]}"

# 3b. learn on the device-resident rollout (torch env on the device) against the host one (numpy env), row by row
run device_train_throughput 70 device_train_throughput.log "$PY" "$REPO/benchmarks/device_train_throughput.py" \
  --device "$DEVICE" "${DT[@]}" --json "$OUT_DIR/device_train_throughput.json"

# 4. paper-scale split coverage, phase 1: the yml's layout (20 x 250) and a wide one of the same batch, each
#    with the numpy env and the torch env on the device; the wall clock of the paper's budgets
for layout in yml wide; do
  for env_device in numpy "$DEVICE"; do
    extra=()
    [ "$layout" = wide ] && extra=("${SLICE_WIDE[@]}")
    run "slice_${layout}_${env_device}" 40 "slice_${layout}_${env_device}.log" "$PY" "$REPO/benchmarks/paper_slice.py" \
      --env "$SLICE_ENV" --phases cooperative --device "$DEVICE" --env-device "$env_device" \
      --iterations "$SLICE_ITER" "${extra[@]}" --json "$OUT_DIR/slice_${layout}_${env_device}.json"
  done
done

# 5. the same phase through the zoo's command (the user's path), if rl_zoo3 is installed: a few iterations
if "$PY" -c "import rl_zoo3" 2>/dev/null; then
  if [ "$DRY" = 1 ]; then N=2048; else N=20000; fi
  run zoo_train 60 zoo_train.log "$PY" -m zoo.train --env "$SLICE_ENV" --phase cooperative -n "$N" \
    --device "$DEVICE" --env-kwargs "device:'$DEVICE'" --eval-freq -1 --save-freq -1 --no-resume \
    -f "$OUT_DIR/zoo_logs" --seed 0
else
  echo "rl_zoo3 is not installed: zoo.train skipped (carry its wheels with --wheels)" | tee "$OUT_DIR/zoo_train.log"
  printf 'zoo_train\tskipped\t0\n' >> "$OUT_DIR/steps.tsv"
fi

# ------------------------------------------------------------------------------------------- summary
{
  echo "# GPU session $(date -u +%Y-%m-%dT%H:%MZ), device $DEVICE$([ "$DRY" = 1 ] && echo ', dry run (tiny sizes)')"
  echo
  echo '```'; cat "$OUT_DIR/machine.txt"; echo '```'
  echo; echo "## Steps"; echo; echo '```'; cat "$OUT_DIR/steps.tsv"; echo '```'
  echo; echo "## Equality test"; echo; echo '```'; tail -5 "$OUT_DIR/tests.log"; echo '```'
  echo; echo "## Env throughput (benchmarks/env_device_throughput.py)"; echo; cat "$OUT_DIR/env_throughput.md"
  echo; echo "## Learner (benchmarks/train_throughput.py)"; echo
  grep '^|\|efficiency\|worlds x' "$OUT_DIR/train_throughput.log" || { echo '```'; tail -4 "$OUT_DIR/train_throughput.log"; echo '```'; }
  echo; echo "## Device-resident rollout (benchmarks/device_train_throughput.py)"; echo
  grep '^|\|^# ' "$OUT_DIR/device_train_throughput.log" || { echo '```'; tail -4 "$OUT_DIR/device_train_throughput.log"; echo '```'; }
  for f in "$OUT_DIR"/slice_*.log; do
    echo; echo "## $(basename "$f" .log) (benchmarks/paper_slice.py)"; echo
    grep '^|\|^#\|^all' "$f" || { echo '```'; tail -4 "$f"; echo '```'; }
  done
  echo; echo "## zoo.train"; echo; echo '```'; grep -E 'fps|total_timesteps|error|exit' "$OUT_DIR/zoo_train.log" | tail -6; echo '```'
} > "$OUT_DIR/summary.md" 2>&1
rm -rf "$OUT_DIR/zoo_logs"
if [ -n "$BUNDLE" ]; then
  mkdir -p "$BUNDLE" && cp "$OUT_DIR/summary.md" "$BUNDLE/" \
    && tar czf "$BUNDLE/gpu_session.tar.gz" -C "$(dirname "$OUT_DIR")" "$(basename "$OUT_DIR")"
fi
echo "session done in $(($(date +%s) - START)) s; record in $OUT_DIR (summary.md)"
