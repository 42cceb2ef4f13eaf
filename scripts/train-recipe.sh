#!/usr/bin/env bash
# The shipped model's recipe on layout laco-world-v13, from scratch, in four runs.
#
#   scripts/train-recipe.sh OUT [FIRST_STAGE]
#
# Writes OUT/1 .. OUT/4 (each a `laco train` output: model/, train.json, loss.png) and
# OUT/recipe.log (every stage's wall time). FIRST_STAGE (1-4, default 1) resumes the
# recipe at a later stage from the earlier stages' models already in OUT. The model to
# ship is OUT/4/model. Deterministic: the same commands give the same weights.
#
# Stages (docs/collaboration-log.md has what each one did to the model):
#   1. from scratch: driving, descriptions, text contexts, collaboration samples,
#      DAgger rounds (ego-only and LACO) at steps 900 and 1500;
#   2. continuation at half the rate with two DAgger rounds (steps 1 and 450);
#   3. continuation with one DAgger round at its start;
#   4. descriptions only: what descriptions read and no driving frame does.
set -euo pipefail
out=${1:?usage: scripts/train-recipe.sh OUT [FIRST_STAGE]}
first=${2:-1}
laco=${LACO:-target/release/laco}
[ -x "$laco" ] || { echo "no $laco: run cargo build --release -p laco-cli first (or set LACO)" >&2; exit 2; }
mkdir -p "$out"
data=(--seed 4 --routes 100 --overtake-routes 30 --shift-repeat 3 --caution-repeat 15 --sensor-labels)

stage() {
  local n=$1; shift
  [ "$n" -lt "$first" ] && return 0
  local t0=$SECONDS
  "$laco" train --out "$out/$n" "$@"
  echo "stage $n: $((SECONDS - t0)) s" | tee -a "$out/recipe.log"
}

stage 1 "${data[@]}" --features laco-world-v13 --suite-routes true --seeds 2 --every 2 \
  --noise 0.25 --stall-share 0 --steps 1800 --batch 24 --lr 0.001 --mix 0.4,0.4,0.15 \
  --hidden 128 --layers 6 --heads 4 --kv-heads 2 --mlp 384 --dagger-at 900,1500 \
  --dagger-comm noncollab,laco --traffic 60 --collab-mix 0.2,0.2 --collab-depths 1,2,3,6 \
  --collab-repeat 6
stage 2 "${data[@]}" --init "$out/1/model" --mix 0.35,0.55,0.1 --collab-mix 0.2,0.2 \
  --collab-repeat 6 --steps 900 --lr 0.0005 --dagger-at 1,450 --dagger-comm noncollab,laco
stage 3 "${data[@]}" --init "$out/2/model" --mix 0.3,0.6,0.1 --collab-mix 0.15,0.15 \
  --collab-repeat 6 --steps 700 --lr 0.0005 --dagger-at 1 --dagger-comm noncollab,laco
stage 4 --seed 4 --routes 100 --overtake-routes 30 --shift-repeat 3 --init "$out/3/model" \
  --mix 0,1,0 --collab-mix 0,0 --steps 600 --lr 0.001 --no-dagger --checkpoint-every 200 \
  --train-only describe
echo "recipe done: $(awk '/^stage/ {s += $3} END {print s}' "$out/recipe.log") s; model in $out/4/model" | tee -a "$out/recipe.log"
