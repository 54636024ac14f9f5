#!/usr/bin/env bash
# The paper's pipeline for one task and seed: a one-pipeline `python -m zoo.grid --engine serial`
# (zoo/grid.py defines the pipeline: three phases, zoo.evaluate on each run and its one-way cuts,
# zoo.table, zoo.plot_training, the interpreter on phases 1 and 2, and with --beyond or --arms-race
# the beyond-the-paper steps). For several tasks, seeds or recipes, or to spread them over machines,
# call zoo.grid itself (docs/commands.md).
#
#   scripts/reproduce.sh TASK [--scale mini|medium|paper|smoke] [--seed S] [--log-folder DIR] [--episodes N]
#                             [--recipe default|paper|release] [--conf-file FILE] [--skip-training] [--no-interpret]
#                             [--cooperative-from ATTEMPT] [--beyond [--rounds K] [--sweep-episodes M]]
#                             [--arms-race K]
# TASK: coverage | split_coverage | path_planning | split_non_shared, or an external task (mpe_spread,
# mpe_spread_claims, vmas_dispersion: its registered id, no interpreter), or a registered env id (zoo.grid's).
# Everything lands in DIR (default logs/reproduce/TASK-SCALE-seedS[-RECIPE]); DIR/results holds the table,
# the figures, commands.txt, timings.csv and machine.txt. Run again, the command skips the finished
# steps and resumes a killed phase from its checkpoint. --skip-training keeps every trained run in DIR
# and runs every other step again. --cooperative-from ATTEMPT adopts phase 1 from a search attempt's log
# folder (scripts/search_setting.sh with the same env id, seed and hyperparameters: the same,
# deterministic run; scripts/adopt_cooperative.py checks and copies it) instead of training it again.
# --beyond adds the beyond-the-paper steps in DIR/beyond: sweeps (M episodes, default 50) of runs 1
# and 3, a malicious agent, two defences, two adversaries, and an arms race of K rounds (default 3) in
# DIR/beyond/arms_race; --arms-race K adds that arms race alone (docs/zoo.md).
set -euo pipefail
cd "$(dirname "$0")/.."

usage() { sed -n '2,22p' "$0" | sed 's/^# \{0,1\}//'; exit 2; }
[ $# -ge 1 ] || usage
case "$1" in -h|--help) usage ;; esac
TASK=$1; shift
SCALE=mini; SEED=0; LOGS=""; RECIPE=default; SKIP=0; EXTRA=()
while [ $# -gt 0 ]; do
  case "$1" in
    --scale) SCALE=$2; shift 2 ;;
    --seed) SEED=$2; shift 2 ;;
    --log-folder) LOGS=$2; shift 2 ;;
    --recipe) RECIPE=$2; shift 2 ;;
    --episodes|--conf-file|--rounds|--sweep-episodes|--arms-race) EXTRA+=("$1" "$2"); shift 2 ;;
    --no-interpret|--beyond) EXTRA+=("$1"); shift ;;
    --skip-training) SKIP=1; shift ;;
    --cooperative-from) ADOPT=1; EXTRA+=("$1" "$2"); shift 2 ;;
    -h|--help) usage ;;
    *) echo "error: unknown argument $1" >&2; usage ;;
  esac
done
case "$SCALE" in
  mini|medium|paper|smoke) ;;
  *) echo "error: --scale must be mini, medium or paper (or smoke); got '$SCALE'" >&2; exit 2 ;;
esac
if [ -n "${ADOPT:-}" ] && [ "$SKIP" = 1 ]; then
  echo "error: --cooperative-from does not go with --skip-training" >&2; exit 2
fi
PY=${PYTHON:-.venv/bin/python}
LOGS=${LOGS:-logs/reproduce/${TASK//\//-}-${SCALE}-seed${SEED}$([ "$RECIPE" = default ] || echo "-$RECIPE")}
GRID=(--engine serial --tasks "$TASK" --seeds "$SEED" --scale "$SCALE" --recipes "$RECIPE" --pipeline-folder "$LOGS" "${EXTRA[@]}")
"$PY" -m zoo.grid "${GRID[@]}" --check >/dev/null  # bad input is named (stderr) before anything is written
if [ "$SKIP" = 1 ]; then  # every step but the trainings runs again (the pipeline's and those in beyond/)
  find "$LOGS/results/steps" -name '*.done' ! -name cooperative.done ! -name self_interested.done \
    ! -name re_adapt.done -delete 2>/dev/null || true
  find "$LOGS/beyond" -path '*/results/steps/*.done' 2>/dev/null | while read -r mark; do
    grep -q '"zoo.train"' "$mark" || rm -f "$mark"
  done
fi
exec "$PY" -m zoo.grid "${GRID[@]}"
