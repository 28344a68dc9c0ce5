#!/usr/bin/env bash
# The oracle sweep behind the GSD defaults (docs/gsd_oracle.md): the synthetic scene's
# few-shot split trained with the oracle prior (preset synthetic_oracle) over λ_GSD and ρ, at
# oracle noise 0 (a perfect prior) and an imperfect level, beside --prior none and a run on
# every view. Prints one Markdown row per run (test and train-view PSNR); runs resume.
#
# The split is tests/train_oracle.rs's: 2 views from random initial points (`--init`).
#
#   scripts/oracle_sweep.sh [--out DIR] [--bin PATH] [--noise N] [--iters K] [--init MODE]
set -euo pipefail
out=runs/oracle_sweep
bin=target/release/gsd
noise=1.0
iters=300
init=random
while [ $# -gt 0 ]; do
    case "$1" in
        --out) out=$2; shift 2 ;;
        --bin) bin=$2; shift 2 ;;
        --noise) noise=$2; shift 2 ;;
        --iters) iters=$2; shift 2 ;;
        --init) init=$2; shift 2 ;;
        *) echo "oracle_sweep.sh: unknown argument $1" >&2; exit 2 ;;
    esac
done
mkdir -p "$out"

psnr() { # RUN [--train-views] → mean PSNR
    "$bin" eval --run "$@" 2>&1 | sed -n 's/^mean (.*) PSNR *\([0-9.]*\).*/\1/p' | tail -1
}

run() { # NAME VIEWS ARGS… → one table row
    local name=$1 views=$2
    shift 2
    local dir="$out/$name"
    if [ ! -f "$dir/ckpt_$(printf %06d "$iters").safetensors" ]; then
        rm -rf "$dir"
        "$bin" train --scene synthetic --views "$views" --iters "$iters" --set init="$init" \
            --quiet --out "$dir" "$@" \
            > "$out/$name.log" 2>&1
    fi
    printf '| %s | %s | %s |\n' "$name" "$(psnr "$dir")" "$(psnr "$dir" --train-views)"
}

echo "| run | test PSNR | train PSNR |"
echo "|---|---|---|"
run none 2
oracle=(--config synthetic_oracle --prior gsd)
for w in 1e-3 1e-2 1e-4 1e-1; do
    for n in 0 "$noise"; do
        run "w${w}_noise${n}" 2 "${oracle[@]}" --set gsd.update.weight="$w" \
            --set gsd.oracle.noise="$n"
    done
done
# the guidance part of the update is ~1e-3·ρ of the unguided part here (log.jsonl)
for rho in 1 10 100 1000; do
    run "pixel_rho${rho}_noise0" 2 "${oracle[@]}" --set gsd.update.semantic=pixel \
        --set gsd.update.rho="$rho"
done
for rho in 100 1000; do
    run "pixel_rho${rho}_noise${noise}" 2 "${oracle[@]}" --set gsd.update.semantic=pixel \
        --set gsd.update.rho="$rho" --set gsd.oracle.noise="$noise"
done
run every_view every
