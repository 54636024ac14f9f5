#!/usr/bin/env bash
# The white-box message interpreter on one task's reproduction (scripts/reproduce.sh's runs):
# python -m zoo.interpret on the cooperative run (phase 1) and the self-interested run (phase 2),
# encoder messages -> own task channel, and GNN messages -> the local view of global coverage
# (coverage tasks) or -> the own goal (path planning).
#
#   scripts/interpret.sh TASK [--scale mini|paper] [--seed S] [--log-folder DIR] [--n-samples N]
#                             [--epochs E]
# Defaults: DIR = logs/reproduce/TASK-SCALE-seedS; mini: 26000 samples, 50 epochs (about 5 minutes
# a task on 2 CPU cores); paper: the paper's 65000 samples and 200 epochs. Outputs land in each
# run's interpreter/ folder; commands and wall-clock times are appended to DIR/results.
set -euo pipefail
cd "$(dirname "$0")/.."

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
case "$TASK" in
  coverage) NAME=Coverage; SECOND=global ;;
  split_coverage) NAME=SplitCoverage; SECOND=global ;;
  path_planning) NAME=PathPlanning; SECOND=local ;;
  split_non_shared) NAME=SplitNonShared; SECOND=global ;;
  *) echo "error: TASK must be one of coverage, split_coverage, path_planning, split_non_shared; got '$TASK'" >&2; exit 2 ;;
esac
case "$SCALE" in
  mini) ENV="AdvComm/${NAME}Mini-v0"; SAMPLES=${SAMPLES:-26000}; EPOCHS=${EPOCHS:-50} ;;
  paper) ENV="AdvComm/${NAME}-v0"; SAMPLES=${SAMPLES:-65000}; EPOCHS=${EPOCHS:-200} ;;
  *) echo "error: --scale must be mini or paper; got '$SCALE'" >&2; exit 2 ;;
esac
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
    echo "+ $PY -m zoo.interpret --env $ENV -f $LOGS --exp-id $exp --n-samples $SAMPLES --epochs $EPOCHS --source $1 --target $2 --seed 0 --num-threads 1 --no-progress" | tee -a "$RESULTS/commands.txt"
    start=$SECONDS
    "$PY" -m zoo.interpret --env "$ENV" -f "$LOGS" --exp-id "$exp" --n-samples "$SAMPLES" --epochs "$EPOCHS" \
      --source "$1" --target "$2" --seed 0 --num-threads 1 --no-progress
    echo "interpret_${exp}_$1_$2,$((SECONDS - start))" >> "$RESULTS/timings.csv"
  done
done
echo "Done: ${RUN}_1/interpreter ${RUN}_2/interpreter"
