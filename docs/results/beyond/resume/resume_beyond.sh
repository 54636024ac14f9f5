#!/usr/bin/env bash
# One-off: resume scripts/beyond.sh after the machine stopped during step 3 (defence_attention).
# Steps 1-2 (sweeps of runs 1 and 3, malicious) had finished; their records stay. Same commands as beyond.sh.
set -euo pipefail
SEED=$1; cd /work/wt/run$((SEED + 1))
. scripts/pipeline.sh
task_env split_coverage mini
PY=.venv/bin/python; EPISODES=100; SWEEP_EPISODES=50; ROUNDS=3; CONF=hyperparams/ppo_advcomm.yml
REPRO=/work/main/logs/reproduce/split_coverage-mini-seed$SEED
LOGS=/work/main/logs/beyond/split_coverage-mini-seed$SEED
BASE="$REPRO/ppo_advcomm/${DASHED}"; TWO="$LOGS/two_adversaries"
RESULTS=$LOGS/results
rm -rf "$LOGS/ppo_advcomm/${DASHED}_2" "$LOGS/ppo_advcomm/${DASHED}_3" "$TWO" "$LOGS/arms_race"
echo "# resumed after a machine stop: the unfinished defence_attention run was deleted and rerun" >> "$RESULTS/commands.txt"
SWEEPS=(--n-episodes "$SWEEP_EPISODES" --seed 0 --no-progress
        --sweep link_drop=0,0.5,1 --sweep message_noise=0,1,2 --sweep faulty_fraction=0,0.34,1)
evaluate() {
  step "evaluate_$1" "$PY" -m zoo.evaluate --env "$ENV" -f "$2" --exp-id "$3" --n-episodes "$EPISODES" --seed 0 --no-progress
  if [ "${4:-}" = sweep ]; then
    step "sweep_$1" "$PY" -m zoo.evaluate --env "$ENV" -f "$2" --exp-id "$3" "${SWEEPS[@]}"
  fi
}
COMMON=(--env "$ENV" --seed "$SEED" --eval-freq "$EVAL_FREQ" --eval-episodes 16 --num-threads 1 --conf-file "$CONF")
step defence_attention "$PY" -m zoo.train "${COMMON[@]}" -f "$LOGS" --phase re_adapt -i "${BASE}_2/${DASHED}.zip" \
  -params "defences:{'robust_aggregation':'attention'}"
step defence_dropout "$PY" -m zoo.train "${COMMON[@]}" -f "$LOGS" --phase re_adapt -i "${BASE}_2/${DASHED}.zip" \
  -params "defences:{'message_dropout':0.2}"
TWORUN="$TWO/ppo_advcomm/${DASHED}"
step two_cooperative "$PY" -m zoo.train "${COMMON[@]}" -f "$TWO" --phase cooperative \
  --env-kwargs n_self_interested:2 "inactive_agents:[0,1]"
step two_self_interested "$PY" -m zoo.train "${COMMON[@]}" -f "$TWO" --phase self_interested \
  -i "${TWORUN}_1/${DASHED}.zip" --env-kwargs n_self_interested:2
step two_re_adapt "$PY" -m zoo.train "${COMMON[@]}" -f "$TWO" --phase re_adapt \
  -i "${TWORUN}_2/${DASHED}.zip" --env-kwargs n_self_interested:2
evaluate malicious "$LOGS" 1
evaluate attention "$LOGS" 2 sweep
evaluate dropout "$LOGS" 3 sweep
for exp in 1 2 3; do evaluate "two_$exp" "$TWO" "$exp"; done
step arms_race scripts/arms_race.sh split_coverage --rounds "$ROUNDS" --scale mini --seed "$SEED" --episodes "$EPISODES" --log-folder "$LOGS/arms_race" --conf-file "$CONF"
write_machine "$PY"
echo "Done: $LOGS"
echo QUEUE_DONE
