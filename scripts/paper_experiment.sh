#!/usr/bin/env bash
# The paper's protocol in simulation, with two recording processes at a time (one per core of a
# 2-core machine). `qgf demo --full` runs the same protocol one step after another.
#
#   scripts/paper_experiment.sh data/paper            # the paper's scale (see the variables below)
#   CRITIC_EPISODES=40 EVAL_EPISODES=20 scripts/paper_experiment.sh data/small
#
# Every step is a plain qgf command and is printed before it runs.
set -euo pipefail
D=${1:-data/paper}
QGF=${QGF:-.venv/bin/qgf}
CRITIC_EPISODES=${CRITIC_EPISODES:-100}      # base-policy rollouts for the critic (paper: 100)
EVAL_EPISODES=${EVAL_EPISODES:-40}           # per condition (paper: 40)
DISTRACTOR_EPISODES=${DISTRACTOR_EPISODES:-12}  # per condition with the tape measure (paper: 11 and 12)
SWEEP_EPISODES=${SWEEP_EPISODES:-12}         # per beta of the preliminary sweep (0 skips it)
EPOCHS=${EPOCHS:-20}                         # critic epochs (paper: 20)
TRAIN_ARGS=${TRAIN_ARGS:-}                   # e.g. "--dim-model 128 --layers 2" for a smaller critic on CPU
POLICY_ARGS=${POLICY_ARGS:-}                 # e.g. "--policy path/to/checkpoint" (default: shipped policy)
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1} HF_HUB_OFFLINE=${HF_HUB_OFFLINE:-1}

run() { echo "+ qgf $*" >&2; $QGF "$@"; }
# pair NAME CONDITION EPISODES SEED [record args...]: two processes, seeds SEED.. and SEED+EPISODES/2..
pair() {
  local name=$1 cond=$2 n=$3 seed=$4; shift 4
  local half=$(( n / 2 )) rest=$(( n - n / 2 ))
  echo "+ qgf record --name $name-a --condition $cond --episodes $half --seed $seed $* &"
  echo "+ qgf record --name $name-b --condition $cond --episodes $rest --seed $(( seed + half )) $*"
  $QGF record --data-dir "$D" $POLICY_ARGS --name "$name-a" --condition "$cond" --episodes "$half" --seed "$seed" "$@" > "$D/logs/$name-a.log" 2>&1 &
  local pid=$!
  $QGF record --data-dir "$D" $POLICY_ARGS --name "$name-b" --condition "$cond" --episodes "$rest" --seed $(( seed + half )) "$@" > "$D/logs/$name-b.log" 2>&1
  wait $pid
  tail -n 2 "$D/logs/$name-a.log" "$D/logs/$name-b.log" | tr '\r' '\n' | grep -E "Recorded|successes" || true
}

mkdir -p "$D/logs"
date -u +"start %FT%TZ"
# 1. rollouts of the frozen base policy for the critic (seeds 0..)
pair critic critic-rollouts "$CRITIC_EPISODES" 0
# 2-4. chunks, tokens, critic
run align "$D/raw/critic-a" "$D/raw/critic-b" --out "$D/chunks.h5" --val-episodes $(( CRITIC_EPISODES / 10 )) --seed 0 --data-dir "$D"
run extract "$D/chunks.h5" --data-dir "$D"
run train "$D/chunks.h5" --epochs "$EPOCHS" --name critic --data-dir "$D" $TRAIN_ARGS
# 5. evaluation on seeds never used for the critic's data (100000..), paired across conditions
pair baseline baseline "$EVAL_EPISODES" 100000
pair qgf-beta2 qgf-beta2 "$EVAL_EPISODES" 100000 --critic latest --beta 2
# 6. the distractor
if [ "$DISTRACTOR_EPISODES" -gt 0 ]; then
  pair distractor-baseline tape-distractor-baseline "$DISTRACTOR_EPISODES" 150000 --distractor
  pair distractor-qgf tape-distractor-qgf-beta2 "$DISTRACTOR_EPISODES" 150000 --distractor --critic latest --beta 2
fi
# 7. the preliminary beta sweep (seeds 200000..)
if [ "$SWEEP_EPISODES" -gt 0 ]; then
  for beta in 0.5 2 4; do
    pair "sweep-beta$beta" "sweep-qgf-beta$beta" "$SWEEP_EPISODES" 200000 --critic latest --beta "$beta"
  done
  pair sweep-baseline sweep-baseline "$SWEEP_EPISODES" 200000
fi
# 8. the tallies
run report --data-dir "$D" --baseline baseline --format markdown | tee "$D/report.md"
run report --data-dir "$D" --baseline baseline --format json > "$D/report.json"
run report --data-dir "$D" --baseline baseline --plot "$D/report.png" > /dev/null
date -u +"end %FT%TZ"
