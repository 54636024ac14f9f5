# What the pipeline scripts (reproduce.sh, interpret.sh, arms_race.sh, beyond.sh) share: the task and
# scale names, and the records of what ran. Sourced by them, not run.

# task_env TASK SCALE: set NAME (the env's stem), ENV (its id), DASHED (its folder name) and
# EVAL_FREQ (the training-time evaluation period), or exit 2 naming the bad argument.
# The external tasks (sb3_advcomm.wrappers.tasks: mpe_spread, mpe_spread_claims, vmas_dispersion)
# have one scale, their registered id, and no interpreter (it decodes grid views).
task_env() {
  EXTERNAL=0
  case "$1" in
    coverage) NAME=Coverage ;;
    split_coverage) NAME=SplitCoverage ;;
    path_planning) NAME=PathPlanning ;;
    split_non_shared) NAME=SplitNonShared ;;
    mpe_spread|mpe_spread_claims|vmas_dispersion)
      case "$1" in
        mpe_spread) ENV="AdvComm/MPE-SimpleSpread-v0" ;;
        mpe_spread_claims) ENV="AdvComm/MPE-SpreadClaims-v0" ;;
        vmas_dispersion) ENV="AdvComm/VMAS-Dispersion-v0" ;;
      esac
      EXTERNAL=1; EVAL_FREQ=25000; DASHED=${ENV//\//-}; return 0 ;;
    *) echo "error: TASK must be one of coverage, split_coverage, path_planning, split_non_shared, mpe_spread, mpe_spread_claims, vmas_dispersion; got '$1'" >&2; exit 2 ;;
  esac
  case "$2" in
    mini) ENV="AdvComm/${NAME}Mini-v0"; EVAL_FREQ=25000 ;;
    medium)
      case "$1" in
        coverage|path_planning) ENV="AdvComm/${NAME}Medium-v0"; EVAL_FREQ=25000 ;;
        *) echo "error: --scale medium exists for coverage and path_planning only (MEDIUM_PRESETS); got TASK '$1'" >&2; exit 2 ;;
      esac ;;
    paper) ENV="AdvComm/${NAME}-v0"; EVAL_FREQ=250000 ;;
    *) echo "error: --scale must be mini, medium or paper; got '$2'" >&2; exit 2 ;;
  esac
  DASHED=${ENV//\//-}
}

# start_records RESULTS SKIP: create RESULTS and empty its commands.txt and timings.csv, unless SKIP
# is 1 and a timings.csv is there already (--skip-training keeps the training's records).
start_records() {
  RESULTS=$1
  mkdir -p "$RESULTS"
  if [ "$2" = 0 ] || [ ! -f "$RESULTS/timings.csv" ]; then
    : > "$RESULTS/commands.txt"
    echo "step,seconds" > "$RESULTS/timings.csv"
  fi
}

# step NAME command...: run the command, appending it to $RESULTS/commands.txt and its wall-clock
# seconds to $RESULTS/timings.csv.
step() {
  local name=$1; shift
  echo "+ $*" | tee -a "$RESULTS/commands.txt"
  local start=$SECONDS
  "$@"
  echo "$name,$((SECONDS - start))" >> "$RESULTS/timings.csv"
}

# write_machine PYTHON: the machine, the CPU, the Python version, the commit and the versions of the
# packages that decide the numbers into $RESULTS/machine.txt (runs repeat to the last digit only on
# the same CPU and libraries: docs/results/coverage/search.md section 4).
write_machine() {
  {
    echo "machine: $(uname -m), $(nproc) cores; python: $("$1" -c 'import platform; print(platform.python_version())')"
    echo "cpu: $(grep -m1 'model name' /proc/cpuinfo 2>/dev/null | cut -d: -f2- | sed 's/^ *//' || true)"
    echo "commit: $(git rev-parse --short HEAD 2>/dev/null || echo unknown)"
    "$1" -c 'import importlib.metadata as m
print("packages: " + ", ".join(f"{p} {m.version(p)}" for p in ("torch", "numpy", "stable-baselines3", "gymnasium", "rl_zoo3")))' 2>/dev/null || true
  } > "$RESULTS/machine.txt"
}
