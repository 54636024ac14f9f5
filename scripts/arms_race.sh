#!/usr/bin/env bash
# An arms race for one task, from ONE cooperative run:
#   cooperative -> round 1: self-interested (-i cooperative) -> re-adapt (-i that self-interested run)
#               -> round 2: self-interested (-i round 1's re-adapt run) -> re-adapt -> ... (K rounds)
#   with zoo.evaluate on each run as soon as it is trained, then zoo.arms_race (the per-round table
#   and figure: both roles' returns with adversarial communication on).
#
#   scripts/arms_race.sh TASK --rounds K [--scale mini|medium|paper] [--seed S] [--log-folder DIR] [--episodes N]
#                                        [--conf-file FILE] [--skip-training]
# TASK: coverage | split_coverage | path_planning | split_non_shared. --scale, --seed, --episodes as in
# scripts/reproduce.sh; each phase trains its budget in the hyperparameter file (--conf-file, default
# hyperparams/ppo_advcomm.yml). Runs: DIR/ppo_advcomm/<env>_1 the cooperative run, <env>_2r and
# <env>_(2r+1) round r's self-interested and re-adapt runs. DIR defaults to
# logs/arms_race/TASK-SCALE-seedS; DIR/results holds arms_race.csv|md|png, commands.txt, timings.csv and
# machine.txt. --skip-training re-uses the 1 + 2K runs already in DIR (and evaluates them again).
# It runs from the repository root: relative DIR and FILE paths are taken from there.
set -euo pipefail
cd "$(dirname "$0")/.."
. scripts/pipeline.sh

usage() { sed -n '2,16p' "$0" | sed 's/^# \{0,1\}//'; exit 2; }
[ $# -ge 1 ] || usage
case "$1" in -h|--help) usage ;; esac
TASK=$1; shift
ROUNDS=""; SCALE=mini; SEED=0; LOGS=""; EPISODES=100; SKIP=0; CONF=hyperparams/ppo_advcomm.yml
while [ $# -gt 0 ]; do
  case "$1" in
    --rounds) ROUNDS=$2; shift 2 ;;
    --scale) SCALE=$2; shift 2 ;;
    --seed) SEED=$2; shift 2 ;;
    --log-folder) LOGS=$2; shift 2 ;;
    --episodes) EPISODES=$2; shift 2 ;;
    --conf-file) CONF=$2; shift 2 ;;
    --skip-training) SKIP=1; shift ;;
    -h|--help) usage ;;
    *) echo "error: unknown argument $1" >&2; usage ;;
  esac
done
case "$ROUNDS" in
  ''|*[!0-9]*|0) echo "error: --rounds must be a whole number >= 1; got '$ROUNDS'" >&2; exit 2 ;;
esac
task_env "$TASK" "$SCALE"
[ -f "$CONF" ] || { echo "error: --conf-file $CONF does not exist" >&2; exit 2; }
PY=${PYTHON:-.venv/bin/python}
LOGS=${LOGS:-logs/arms_race/${TASK}-${SCALE}-seed${SEED}}
RESULTS="$LOGS/results"
RUN="$LOGS/ppo_advcomm/${DASHED}"
LAST=$((2 * ROUNDS + 1))  # the last run's id
if [ "$SKIP" = 0 ] && [ -e "${RUN}_1" ]; then  # checked before the records below are reset
  echo "error: $LOGS already holds runs; pick another --log-folder or pass --skip-training" >&2; exit 2
fi
for exp in $(seq 1 "$LAST"); do
  if [ "$SKIP" = 1 ] && [ ! -d "${RUN}_$exp" ]; then
    echo "error: --skip-training: ${RUN}_$exp is missing (--rounds $ROUNDS needs runs 1..$LAST)" >&2; exit 2
  fi
done
start_records "$RESULTS" "$SKIP"


phase_of() {  # phase_of EXP_ID: cooperative, self_interested_R or re_adapt_R (R: the round)
  if [ "$1" = 1 ]; then echo cooperative
  elif [ $(($1 % 2)) = 0 ]; then echo "self_interested_$(($1 / 2))"
  else echo "re_adapt_$((($1 - 1) / 2))"; fi
}

evaluate() {  # evaluate EXP_ID
  step "evaluate_$(phase_of "$1")" "$PY" -m zoo.evaluate --env "$ENV" -f "$LOGS" --exp-id "$1" --n-episodes "$EPISODES" --seed 0
}

COMMON=(--env "$ENV" --conf-file "$CONF" --seed "$SEED" -f "$LOGS" --eval-freq "$EVAL_FREQ" --eval-episodes 16
  --num-threads 1)
if [ "$SKIP" = 0 ]; then
  step cooperative "$PY" -m zoo.train "${COMMON[@]}" --phase cooperative
  evaluate 1
  for exp in $(seq 2 "$LAST"); do  # round r: run 2r self-interested, run 2r+1 re-adapt, each from the run before
    name=$(phase_of "$exp")
    step "$name" "$PY" -m zoo.train "${COMMON[@]}" --phase "${name%_*}" -i "${RUN}_$((exp - 1))/${DASHED}.zip"
    evaluate "$exp"
  done
else
  for exp in $(seq 1 "$LAST"); do evaluate "$exp"; done
fi
FOLDERS=()
for exp in $(seq 1 "$LAST"); do FOLDERS+=("${RUN}_$exp"); done
step arms_race "$PY" -m zoo.arms_race "${FOLDERS[@]}" -o "$RESULTS"
write_machine "$PY"
echo "Done: $RESULTS"
