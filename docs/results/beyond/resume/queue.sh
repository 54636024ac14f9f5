#!/usr/bin/env bash
# One core's queue: the reproduction of split coverage (mini) with the current defaults, then beyond.
set -uo pipefail
SEED=$1; cd /work/wt/run$((SEED + 1))
scripts/reproduce.sh split_coverage --seed $SEED --no-interpret --log-folder /work/main/logs/reproduce/split_coverage-mini-seed$SEED > /work/main/logs/reproduce_seed$SEED.log 2>&1
scripts/beyond.sh split_coverage --seed $SEED --reproduce /work/main/logs/reproduce/split_coverage-mini-seed$SEED --log-folder /work/main/logs/beyond/split_coverage-mini-seed$SEED > /work/main/logs/beyond_seed$SEED.log 2>&1
echo QUEUE_DONE >> /work/main/logs/beyond_seed$SEED.log
