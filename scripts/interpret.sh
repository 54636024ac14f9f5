#!/usr/bin/env bash
# The white-box message interpreter on one task's reproduction (scripts/reproduce.sh's runs):
# python -m zoo.interpret on the cooperative run (phase 1) and the self-interested run (phase 2),
# encoder messages -> own task channel, and GNN messages -> the local view of global coverage
# (coverage tasks) or -> the own goal (path planning).
#
#   scripts/interpret.sh TASK [--scale mini|medium|paper] [--seed S] [--log-folder DIR] [--n-samples N]
#                             [--epochs E]
# Defaults: DIR = logs/reproduce/TASK-SCALE-seedS; mini and medium: 26000 samples, 50 epochs (about 5 minutes
# a task on 2 CPU cores); paper: the paper's 65000 samples and 200 epochs. Outputs land in each
# run's interpreter/ folder; commands and wall-clock times are appended to DIR/results.
set -euo pipefail
cd "$(dirname "$0")/.."
. scripts/pipeline.sh

usage() { sed -n '2,11p' "$0" | sed 's/^# \{0,1\}//'; exit 2; }
[ $# -ge 1 ] || usage
TASK=$1; shift
SCALE=mini; SEED=0; LOGS=""; SAMPLES=""; EPOCHS=""
while [ $# -gt 0 ]; do
  case "$1" in
    --scale) SCALE=$2; shift 2 ;;
    --seed) SEED=$2; shift 2 ;;
    --log-folder) LOGS=$2; shift 2 ;;
    --n-samples) SAMPLES=$2; shift 2 ;;
    --epochs) EPOCHS=$2; shift 2 ;;
    -h|--help) usage ;;
    *) echo "error: unknown argument $1" >&2; usage ;;
  esac
done
task_env "$TASK" "$SCALE"
SECOND=global  # the GNN messages' target: the local view of global coverage, or the own goal
[ "$TASK" = path_planning ] && SECOND=local
if [ "$SCALE" = paper ]; then SAMPLES=${SAMPLES:-65000}; EPOCHS=${EPOCHS:-200}; else SAMPLES=${SAMPLES:-26000}; EPOCHS=${EPOCHS:-50}; fi
PY=${PYTHON:-.venv/bin/python}
LOGS=${LOGS:-logs/reproduce/${TASK}-${SCALE}-seed${SEED}}
RESULTS="$LOGS/results"
RUN="$LOGS/ppo_advcomm/${ENV//\//-}"
for exp in 1 2; do
  [ -d "${RUN}_$exp" ] || { echo "error: no run ${RUN}_$exp: run scripts/reproduce.sh $TASK first" >&2; exit 2; }
done
mkdir -p "$RESULTS"
[ -f "$RESULTS/timings.csv" ] || echo "step,seconds" > "$RESULTS/timings.csv"

for exp in 1 2; do
  for pair in "encoder local" "gnn $SECOND"; do
    set -- $pair
    step "interpret_${exp}_$1_$2" "$PY" -m zoo.interpret --env "$ENV" -f "$LOGS" --exp-id "$exp" \
      --n-samples "$SAMPLES" --epochs "$EPOCHS" --source "$1" --target "$2" --seed 0 --num-threads 1 --no-progress
  done
done
echo "Done: ${RUN}_1/interpreter ${RUN}_2/interpreter"
