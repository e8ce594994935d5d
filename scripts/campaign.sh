#!/usr/bin/env bash
# Issue-14 campaign in simulation: critic data at the simulator's scale, a converged critic, and the
# paired evaluation that can show an effect. Every step is a plain qgf command, printed before it runs;
# recording uses every core (`qgf record --workers`), episodes still seeded and written in order.
#
#   scripts/campaign.sh data/campaign                              # the full run (see the variables; ~5 h on 2 cores)
#   CRITIC_EPISODES=60 EVAL_EPISODES=20 scripts/campaign.sh data/small
#
# Resumable: a step whose output exists is skipped (recording resumes with --resume).
set -euo pipefail
D=${1:-data/campaign}
QGF=${QGF:-.venv/bin/qgf}
WORKERS=${WORKERS:-$(nproc)}
CRITIC_EPISODES=${CRITIC_EPISODES:-9700}    # frozen-policy rollouts for the critic (the shipped critic's scale: ~3 h on 2 cores)
SCENE_REPEATS=${SCENE_REPEATS:-8}           # noise draws per critic scene (contrast between chunks of one scene)
SESSION_EPISODES=${SESSION_EPISODES:-300}   # critic data in sessions of at most this many episodes (each its own seed range)
CRITIC_TIMEOUT=${CRITIC_TIMEOUT:-30}        # critic data's clock in s (no success took over 16.4 s in 387 measured episodes)
EVAL_EPISODES=${EVAL_EPISODES:-400}         # per condition, held-out paired seeds EVAL_SEED..
EVAL_SEED=${EVAL_SEED:-100600}              # the sixth pass's confirmation range (docs/results.md)
TRAIN_ARGS=${TRAIN_ARGS---contrast-weight 1 --steps 6000 --select-by last}  # the shipped critic's setting; TRAIN_ARGS="" for the sim preset, or "--preset paper"
CONDITIONS=${CONDITIONS:-"baseline qgf-beta2 bon64-rerank bon64-guided"}  # bon64-guided met the target (eighth pass)
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1} HF_HUB_OFFLINE=${HF_HUB_OFFLINE:-1}

run() { echo "+ qgf $*" >&2; $QGF "$@"; }
# record NAME EPISODES SEED [args]: a new session, or top up an interrupted one
record() {
  local name=$1 n=$2 seed=$3; shift 3
  local root="$D/raw/$name" have=0
  if [ -f "$root/qgf_session.json" ]; then
    have=$(python3 -c "import json,sys; print(len(json.load(open(sys.argv[1]))['episodes']))" "$root/qgf_session.json")
    [ "$have" -ge "$n" ] && return 0
    run record --data-dir "$D" --name "$name" --episodes $(( n - have )) --workers "$WORKERS" --resume "$@"
  else
    run record --data-dir "$D" --name "$name" --episodes "$n" --seed "$seed" --workers "$WORKERS" "$@"
  fi
}

mkdir -p "$D"
date -u +"start %FT%TZ"
# 1. critic data: the frozen policy, SCENE_REPEATS noise draws per scene; session k has scene seeds 1000 k ..
left=$CRITIC_EPISODES k=0 sessions=()
while [ "$left" -gt 0 ]; do
  n=$(( left < SESSION_EPISODES ? left : SESSION_EPISODES ))
  record "critic-data-$k" "$n" $(( 1000 * k )) --condition critic-data --scene-repeats "$SCENE_REPEATS" --timeout-s "$CRITIC_TIMEOUT"
  sessions+=("$D/raw/critic-data-$k"); left=$(( left - n )); k=$(( k + 1 ))
done
# 2-4. chunks, tokens, critic (the sim preset; its quality figures are printed and saved beside it)
[ -f "$D/chunks.h5" ] || run align "${sessions[@]}" --out "$D/chunks.h5" --val-episodes $(( CRITIC_EPISODES >= 5 ? CRITIC_EPISODES / 5 : 1 )) --seed 0 --data-dir "$D"
run extract "$D/chunks.h5" --data-dir "$D"
[ -f "$D/critics/critic/config.json" ] || run train "$D/chunks.h5" --name critic --data-dir "$D" $TRAIN_ARGS
# 5. evaluation on held-out seeds, paired across conditions (same scenes and sampler noise)
for cond in $CONDITIONS; do
  case $cond in
    baseline)     record baseline "$EVAL_EPISODES" "$EVAL_SEED" --condition baseline ;;
    qgf-beta*)    record "$cond" "$EVAL_EPISODES" "$EVAL_SEED" --condition "$cond" --critic "$D/critics/critic" --beta "${cond#qgf-beta}" ;;
    bon*-rerank)  n=${cond#bon}; n=${n%-rerank}
                  record "$cond" "$EVAL_EPISODES" "$EVAL_SEED" --condition "$cond" --critic "$D/critics/critic" --best-of-n "$n" --best-of-n-unguided ;;
    bon*-guided)  n=${cond#bon}; n=${n%-guided}
                  record "$cond" "$EVAL_EPISODES" "$EVAL_SEED" --condition "$cond" --critic "$D/critics/critic" --best-of-n "$n" --beta 2 ;;
    *) echo "unknown condition $cond" >&2; exit 2 ;;
  esac
done
# 6. the tallies (Wilson intervals, Fisher and paired McNemar tests against the frozen policy)
run report --data-dir "$D" --baseline baseline --format markdown | tee "$D/report.md"
run report --data-dir "$D" --baseline baseline --format json > "$D/report.json"
date -u +"end %FT%TZ"
