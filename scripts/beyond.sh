#!/usr/bin/env bash
# Beyond the paper, for one task and seed, on top of a reproduction (scripts/reproduce.sh):
#   1. robustness sweeps of the cooperative team (run 1) and the re-adapted team (run 3);
#   2. threat models: a malicious agent (minus the team's reward) trained from run 1, evaluated
#      beside the reproduction's self-interested agent (run 2);
#   3. defences: the team re-adapted from run 2 with learned trust weights (attention) and with
#      message dropout, each evaluated under the phase-2 adversary and swept, beside run 3;
#   4. two adversaries sharing the self-interested role: the three phases from scratch;
#   5. an arms race of --rounds rounds (scripts/arms_race.sh) from a cooperative run of its own.
# Then scripts/collect_beyond.py gathers the tables and figures.
#
#   scripts/beyond.sh TASK [--scale mini|medium|paper] [--seed S] [--reproduce DIR] [--log-folder DIR]
#                          [--episodes N] [--sweep-episodes M] [--rounds K] [--conf-file FILE] [--skip-training]
# Evaluations use N episodes (default 100), sweeps M (default 50): link_drop 0,0.5,1,
# message_noise 0,1,2, faulty_fraction 0,0.34,1 (random faulty messages).
# --reproduce: the reproduction's folder (default logs/reproduce/TASK-SCALE-seedS; it must hold
# runs 1-3). Everything new lands in DIR (default logs/beyond/TASK-SCALE-seedS): DIR/ppo_advcomm
# holds the malicious (1) and defended (2: attention, 3: dropout) runs, DIR/two_adversaries the
# two-adversary pipeline, DIR/arms_race the arms race; DIR/results the commands and timings.
set -euo pipefail
cd "$(dirname "$0")/.."
. scripts/pipeline.sh

usage() { sed -n '2,19p' "$0" | sed 's/^# \{0,1\}//'; exit 2; }
[ $# -ge 1 ] || usage
case "$1" in -h|--help) usage ;; esac
TASK=$1; shift
SCALE=mini; SEED=0; REPRO=""; LOGS=""; EPISODES=100; SWEEP_EPISODES=50; ROUNDS=3; SKIP=0
CONF=hyperparams/ppo_advcomm.yml
while [ $# -gt 0 ]; do
  case "$1" in
    --scale) SCALE=$2; shift 2 ;;
    --seed) SEED=$2; shift 2 ;;
    --reproduce) REPRO=$2; shift 2 ;;
    --log-folder) LOGS=$2; shift 2 ;;
    --episodes) EPISODES=$2; shift 2 ;;
    --sweep-episodes) SWEEP_EPISODES=$2; shift 2 ;;
    --rounds) ROUNDS=$2; shift 2 ;;
    --conf-file) CONF=$2; shift 2 ;;
    --skip-training) SKIP=1; shift ;;
    -h|--help) usage ;;
    *) echo "error: unknown argument $1" >&2; usage ;;
  esac
done
task_env "$TASK" "$SCALE"
PY=${PYTHON:-.venv/bin/python}
REPRO=${REPRO:-logs/reproduce/${TASK}-${SCALE}-seed${SEED}}
LOGS=${LOGS:-logs/beyond/${TASK}-${SCALE}-seed${SEED}}
BASE="$REPRO/ppo_advcomm/${DASHED}"
RUN="$LOGS/ppo_advcomm/${DASHED}"
TWO="$LOGS/two_adversaries"
for exp in 1 2 3; do
  [ -f "${BASE}_${exp}/${DASHED}.zip" ] || { echo "error: $REPRO has no run $exp: run scripts/reproduce.sh $TASK --seed $SEED first" >&2; exit 2; }
done
if [ "$SKIP" = 0 ] && [ -e "${RUN}_1" ]; then
  echo "error: $LOGS already holds runs; pick another --log-folder or pass --skip-training" >&2; exit 2
fi
start_records "$LOGS/results" "$SKIP"
SWEEPS=(--n-episodes "$SWEEP_EPISODES" --seed 0 --no-progress
        --sweep link_drop=0,0.5,1 --sweep message_noise=0,1,2 --sweep faulty_fraction=0,0.34,1)
evaluate() {  # evaluate NAME FOLDER EXP [sweep]: the protocol, and the sweeps with "sweep"
  step "evaluate_$1" "$PY" -m zoo.evaluate --env "$ENV" -f "$2" --exp-id "$3" --n-episodes "$EPISODES" --seed 0 --no-progress
  if [ "${4:-}" = sweep ]; then
    step "sweep_$1" "$PY" -m zoo.evaluate --env "$ENV" -f "$2" --exp-id "$3" "${SWEEPS[@]}"
  fi
}
COMMON=(--env "$ENV" --seed "$SEED" --eval-freq "$EVAL_FREQ" --eval-episodes 16 --num-threads 1 --conf-file "$CONF")

# 1. Sweeps of the reproduction's cooperative and re-adapted teams.
for exp in 1 3; do
  if [ "$SKIP" = 0 ] || [ ! -f "${BASE}_${exp}/sweep_link_drop.csv" ]; then
    step "sweep_reproduce_$exp" "$PY" -m zoo.evaluate --env "$ENV" -f "$REPRO" --exp-id "$exp" "${SWEEPS[@]}"
  fi
done

if [ "$SKIP" = 0 ]; then
  # 2. A malicious agent against the same frozen team.
  step malicious "$PY" -m zoo.train "${COMMON[@]}" -f "$LOGS" --phase self_interested -i "${BASE}_1/${DASHED}.zip" \
    -params "threat_model:'malicious'"
  # 3. Defences, re-adapting against the reproduction's phase-2 adversary.
  step defence_attention "$PY" -m zoo.train "${COMMON[@]}" -f "$LOGS" --phase re_adapt -i "${BASE}_2/${DASHED}.zip" \
    -params "defences:{'robust_aggregation':'attention'}"
  step defence_dropout "$PY" -m zoo.train "${COMMON[@]}" -f "$LOGS" --phase re_adapt -i "${BASE}_2/${DASHED}.zip" \
    -params "defences:{'message_dropout':0.2}"
  # 4. Two adversaries sharing the self-interested role, all three phases.
  TWORUN="$TWO/ppo_advcomm/${DASHED}"
  step two_cooperative "$PY" -m zoo.train "${COMMON[@]}" -f "$TWO" --phase cooperative \
    --env-kwargs n_self_interested:2 "inactive_agents:[0,1]"
  step two_self_interested "$PY" -m zoo.train "${COMMON[@]}" -f "$TWO" --phase self_interested \
    -i "${TWORUN}_1/${DASHED}.zip" --env-kwargs n_self_interested:2
  step two_re_adapt "$PY" -m zoo.train "${COMMON[@]}" -f "$TWO" --phase re_adapt \
    -i "${TWORUN}_2/${DASHED}.zip" --env-kwargs n_self_interested:2
fi
evaluate malicious "$LOGS" 1
evaluate attention "$LOGS" 2 sweep
evaluate dropout "$LOGS" 3 sweep
for exp in 1 2 3; do evaluate "two_$exp" "$TWO" "$exp"; done

# 5. The arms race (its own cooperative run).
ARMS=(scripts/arms_race.sh "$TASK" --rounds "$ROUNDS" --scale "$SCALE" --seed "$SEED" --episodes "$EPISODES" --log-folder "$LOGS/arms_race" --conf-file "$CONF")
[ "$SKIP" = 1 ] && ARMS+=(--skip-training)
step arms_race "${ARMS[@]}"
write_machine "$PY"
echo "Done: $LOGS"
