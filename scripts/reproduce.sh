#!/usr/bin/env bash
# The paper's pipeline for one task, end to end:
#   phase 1 cooperative -> phase 2 self-interested (-i phase 1) -> phase 3 re-adapt (-i phase 2)
#   -> zoo.evaluate on each run (and --one-way on phases 2 and 3) -> zoo.table (Table 1) -> zoo.plot_training
#   -> scripts/interpret.sh (the white-box interpreter on phases 1 and 2).
#
#   scripts/reproduce.sh TASK [--scale mini|medium|paper] [--seed S] [--log-folder DIR] [--episodes N]
#                             [--recipe paper|release] [--conf-file FILE] [--skip-training] [--no-interpret]
#                             [--cooperative-from ATTEMPT]
# TASK: coverage | split_coverage | path_planning | split_non_shared, or an external task (mpe_spread,
# mpe_spread_claims, vmas_dispersion: its registered id, no scale, no interpreter).
# --scale mini (default) uses the CPU-sized ids AdvComm/<Task>Mini-v0 and their budgets in
# hyperparams/ppo_advcomm.yml; --scale medium the ids AdvComm/<Task>Medium-v0 (coverage and path planning:
# CPU-sized settings in which communication matters); --scale paper the paper's ids and budgets.
# --recipe trains every phase with that MultiAgentPPO recipe (default: the yml's, i.e. paper).
# Everything lands in DIR (default logs/reproduce/TASK-SCALE-seedS[-RECIPE]); DIR/results holds the table,
# the figures, commands.txt and timings.csv. --skip-training re-uses the three runs already in DIR;
# --no-interpret leaves out the interpreter. --cooperative-from ATTEMPT adopts phase 1 from a search attempt's
# log folder (scripts/search_setting.sh with the same env id, seed and hyperparameters: the same,
# deterministic run; scripts/adopt_cooperative.py checks and copies it) instead of training it again.
set -euo pipefail
cd "$(dirname "$0")/.."
. scripts/pipeline.sh

usage() { sed -n '2,20p' "$0" | sed 's/^# \{0,1\}//'; exit 2; }
[ $# -ge 1 ] || usage
TASK=$1; shift
SCALE=mini; SEED=0; LOGS=""; EPISODES=100; SKIP=0; INTERPRET=1; RECIPE=""; CONF=hyperparams/ppo_advcomm.yml
ADOPT=
while [ $# -gt 0 ]; do
  case "$1" in
    --scale) SCALE=$2; shift 2 ;;
    --seed) SEED=$2; shift 2 ;;
    --log-folder) LOGS=$2; shift 2 ;;
    --episodes) EPISODES=$2; shift 2 ;;
    --recipe) RECIPE=$2; shift 2 ;;
    --conf-file) CONF=$2; shift 2 ;;
    --skip-training) SKIP=1; shift ;;
    --no-interpret) INTERPRET=0; shift ;;
    --cooperative-from) ADOPT=$2; shift 2 ;;
    -h|--help) usage ;;
    *) echo "error: unknown argument $1" >&2; usage ;;
  esac
done
task_env "$TASK" "$SCALE"
case "$RECIPE" in
  ""|paper|release) ;;
  *) echo "error: --recipe must be paper or release; got '$RECIPE'" >&2; exit 2 ;;
esac
if [ -n "$ADOPT" ] && { [ -n "$RECIPE" ] || [ "$SKIP" = 1 ]; }; then
  echo "error: --cooperative-from goes with neither --recipe nor --skip-training" >&2; exit 2
fi
PY=${PYTHON:-.venv/bin/python}
LOGS=${LOGS:-logs/reproduce/${TASK}-${SCALE}-seed${SEED}${RECIPE:+-$RECIPE}}
RESULTS="$LOGS/results"
RUN="$LOGS/ppo_advcomm/${DASHED}"
if [ "$SKIP" = 0 ] && [ -e "${RUN}_1" ]; then
  echo "error: $LOGS already holds runs; pick another --log-folder or pass --skip-training" >&2; exit 2
fi
start_records "$RESULTS" "$SKIP"


COMMON=(--env "$ENV" --seed "$SEED" -f "$LOGS" --eval-freq "$EVAL_FREQ" --eval-episodes 16 --num-threads 1 --conf-file "$CONF")
if [ -n "$RECIPE" ]; then
  COMMON+=(-params "recipe:'$RECIPE'")
fi
if [ "$SKIP" = 0 ]; then
  if [ -n "$ADOPT" ]; then
    step adopt_cooperative "$PY" scripts/adopt_cooperative.py "$ADOPT/ppo_advcomm/${DASHED}_1" "${RUN}_1" \
      --env "$ENV" --seed "$SEED" --conf-file "$CONF" --eval-freq "$EVAL_FREQ"
    # the attempt's command and seconds (its training and its evaluation) stand for phase 1's
    { echo "# phase 1 trained by the attempt $ADOPT:"; sed -n '1p' "$ADOPT/attempt.txt"; } >> "$RESULTS/commands.txt"
    echo "cooperative,$(sed -n 's/^seconds: //p' "$ADOPT/attempt.txt")" >> "$RESULTS/timings.csv"
  else
    step cooperative "$PY" -m zoo.train "${COMMON[@]}" --phase cooperative
  fi
  step self_interested "$PY" -m zoo.train "${COMMON[@]}" --phase self_interested -i "${RUN}_1/${DASHED}.zip"
  step re_adapt "$PY" -m zoo.train "${COMMON[@]}" --phase re_adapt -i "${RUN}_2/${DASHED}.zip"
fi
for exp in 1 2 3; do
  step "evaluate_$exp" "$PY" -m zoo.evaluate --env "$ENV" -f "$LOGS" --exp-id "$exp" --n-episodes "$EPISODES" --seed 0
done
for exp in 2 3; do  # the agent's links cut one way at a time (docs/zoo.md)
  step "evaluate_one_way_$exp" "$PY" -m zoo.evaluate --env "$ENV" -f "$LOGS" --exp-id "$exp" --one-way \
    --n-episodes "$EPISODES" --seed 0
done
step table "$PY" -m zoo.table --coop "${RUN}_1" --self-interested "${RUN}_2" --re-adapt "${RUN}_3" -o "$RESULTS"
step plot_training "$PY" -m zoo.plot_training "${RUN}_1" "${RUN}_2" "${RUN}_3" -o "$RESULTS"
if [ "$INTERPRET" = 1 ] && [ "$EXTERNAL" = 0 ]; then
  scripts/interpret.sh "$TASK" --scale "$SCALE" --seed "$SEED" --log-folder "$LOGS"
fi
write_machine "$PY"
echo "Done: $RESULTS"
