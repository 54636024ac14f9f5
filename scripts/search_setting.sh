#!/usr/bin/env bash
# One attempt of the search for a setting in which communication matters (docs/results/<task>/search.md):
# train the cooperative phase on a preset id with extra env keywords / hyperparameters, then evaluate
# comms_on, comms_off and the heuristic on seeded episodes.
#
#   scripts/search_setting.sh ENV_ID LOG_FOLDER [--seed S] [--env-kwargs K:V ...] [-params K:V ...]
# Writes LOG_FOLDER/ppo_advcomm/<env>_1/evaluation.md and LOG_FOLDER/attempt.txt (command, seconds).
set -euo pipefail
cd "$(dirname "$0")/.."
[ $# -ge 2 ] || { sed -n '2,7p' "$0" | sed 's/^# \{0,1\}//'; exit 2; }
ENV=$1; LOGS=$2; shift 2
PY=${PYTHON:-.venv/bin/python}
SEED=0
if [ "${1:-}" = "--seed" ]; then SEED=$2; shift 2; fi
if [ -e "$LOGS/ppo_advcomm" ]; then echo "error: $LOGS already holds runs" >&2; exit 2; fi
mkdir -p "$LOGS"
start=$SECONDS
cmd=("$PY" -m zoo.train --env "$ENV" --seed "$SEED" -f "$LOGS" --eval-freq 25000 --eval-episodes 16
  --num-threads 1 --phase cooperative "$@")
echo "+ ${cmd[*]}" | tee "$LOGS/attempt.txt"
"${cmd[@]}"
"$PY" -m zoo.evaluate --env "$ENV" -f "$LOGS" --exp-id 1 --n-episodes 100 --seed 0 --no-progress
echo "seconds: $((SECONDS - start))" | tee -a "$LOGS/attempt.txt"
