#!/usr/bin/env bash
# The oracle prior on real few-shot fern (docs/gsd_oracle.md): a dense reference that has seen
# every view, then 3 views (seed 0, random initial points) without a prior and with the
# oracle of that reference (Eq. 6: guidance off; pixel latent, prior long side 128, 4
# frames, GSD every GSD_EVERY steps from GSD_FROM), and the table of their test views.
#
#   scripts/fern_oracle.sh [OUT_DIR]            (default runs/fern_oracle)
#
# Env: GSD (the binary, default target/release/gsd), GSD_DATA (default ../shared/data),
# ITERS (the 3-view schedule, default 10000), REF_STEP (the dense reference's steps, default
# 2500), GSD_FROM (default 3000), GSD_EVERY (default 2), NICE (default 19).
# The dense reference stops at REF_STEP: `--config llff` resets every opacity at step 3000
# and its step-3000 checkpoint scores 5.5 dB on the test views (9.97 at 3500; it recovers
# to 27.8 by 10k). The oracle run forks the prior-free run at REF_STEP (`gsd train --fork`;
# the two agree until GSD_FROM), so the pair costs one prior-free schedule plus the GSD part.
# Every run checkpoints every 500 steps and resumes when the script is started again.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-runs/fern_oracle}
GSD=${GSD:-target/release/gsd}
DATA=${GSD_DATA:-../shared/data}
SCENE=$DATA/llff/fern
ITERS=${ITERS:-10000}
REF=${REF_STEP:-2500}
FROM=${GSD_FROM:-3000}
EVERY=${GSD_EVERY:-2}
NICE=${NICE:-19}
if [ "$REF" -ge "$FROM" ]; then
  echo "REF_STEP ($REF) must come before GSD_FROM ($FROM): the fork point is REF_STEP" >&2
  exit 2
fi
mkdir -p "$OUT"

# train NAME STOP ARGS...: trains OUT/NAME to step STOP (resuming what is there), once
train() {
  local name=$1 stop=$2; shift 2
  local out=$OUT/$name
  if [ -f "$out/ckpt_$(printf %06d "$stop").safetensors" ]; then return; fi
  local start=()
  if ls "$out"/ckpt_*.safetensors >/dev/null 2>&1; then start=(--resume); fi
  echo "== $name to step $stop" >&2
  nice -n "$NICE" "$GSD" train --scene "$SCENE" --iters "$ITERS" --stop-after "$stop" \
    --set checkpoint_every=500 --set test_every=1000 --quiet --out "$out" "${start[@]}" "$@"
}

score() { # NAME: metrics.json of its newest checkpoint
  [ -f "$OUT/$1/metrics.json" ] || nice -n "$NICE" "$GSD" eval --run "$OUT/$1" >/dev/null
}

# the reference: plain 3DGS on every view (the test views too), from all views' SfM points
train dense "$REF" --views every --config llff --set init=sfm-all --set method=dense_reference
score dense
few=(--views 3 --seed 0 --set init=random)
# the prior-free run to the fork point, a copy of that checkpoint (and of the log so far,
# which the fork copies), then on to the end
fork=$OUT/fork/ckpt_$(printf %06d "$REF").safetensors
if [ ! -f "$fork" ]; then
  train none3 "$REF" "${few[@]}"
  mkdir -p "$OUT/fork"
  cp "$OUT/none3/log.jsonl" "$OUT/fork/"
  cp "$OUT/none3/$(basename "$fork")" "$fork.tmp" && mv "$fork.tmp" "$fork"
fi
train none3 "$ITERS" "${few[@]}"
score none3
gsd_args=(--prior gsd --backend oracle --oracle "$OUT/dense"
  --set gsd.oracle.latent=pixels --set gsd.long_side=128 --set gsd.frames=4
  --set gsd.from_step="$FROM" --set gsd.every="$EVERY"
  --set gsd.update.semantic=off --set gsd.update.depth_guidance=false --set gsd.depth_weight=0)
if ! ls "$OUT"/oracle3/ckpt_*.safetensors >/dev/null 2>&1; then
  echo "== oracle3 forked from $fork" >&2
  nice -n "$NICE" "$GSD" train --scene "$SCENE" --iters "$ITERS" --stop-after "$ITERS" \
    --set checkpoint_every=500 --set test_every=1000 --quiet --out "$OUT/oracle3" \
    --fork "$fork" "${few[@]}" "${gsd_args[@]}"
else
  train oracle3 "$ITERS" "${few[@]}" "${gsd_args[@]}"
fi
score oracle3
"$GSD" eval "$OUT/dense" "$OUT/none3" "$OUT/oracle3"
