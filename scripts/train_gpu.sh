#!/usr/bin/env bash
# Long training of the shipped small Diff-PCR weights on a GPU machine: one command, resumable, run folder
# outside the repository (docs/DIFFPCR.md "Long training over many runs").
#
#   scripts/train_gpu.sh                       # or: RUN=/scratch/runs/small GPUS=4 EPOCHS=60 scripts/train_gpu.sh
#
# Run it again after a stop (time limit, kill, preemption): with RUN/last.pt present it resumes exactly;
# without it, it continues diffpcr/weights/diffpcr_small.pt with its schedule resumed from the weights'
# provenance. Every run appends its validation rows to diffpcr/weights/diffpcr_small_curve.json (+ .png);
# with EXPORT=1 it finally replaces the shipped weights, but only if they validate worse than RUN/best.pt.
#
# Settings (environment):
#   RUN      run folder (default $HOME/runs/diffpcr_small_gpu; must be outside the repository)
#   DATA     data root holding s4dm, s4dlo and mix (default the repository's DATA)
#   EPOCHS   total epochs counted from the first run of the lineage (default 40; the shipped weights are at 4)
#   LR_DECAY ExponentialLR gamma per epoch for the continued schedule (default 0.95; the CPU recipe's 0.7 would
#            leave no learning rate after a few more epochs). Used when a run starts; --resume keeps its own.
#   ROTATION_DEG  rotation augmentation range (default 20, the shipped recipe; 180 with ROTATION_PROB=1.0 is
#            Lepard's full range, for a rotation-robust network)
#   ROTATION_PROB rotation augmentation probability (default 0.5)
#   EMA_DECAY the weight average's decay (train.ema_decay; default 0.999, about the last 1000 steps; "null": off).
#            Checkpoints, validation, best.pt and the export then hold the average. Used when a run starts.
#   GPUS     processes/GPUs (default 1; >1 runs torchrun, batch 2 per GPU)
#   WORKERS  loader workers per process (default 4, each with its own preprocessing cache)
#   SAVE_EVERY  also write last.pt every N steps (default 200)
#   KEEP_EPOCHS 1 (default): also keep every finished epoch's weights as RUN/epochs/epoch_NNN.pt (about 9 MB each),
#            candidates for the gate and for python -m diffpcr.average; 0: only last.pt and best.pt
#   DEVICE   cuda (default) or cpu: the same chain on a CPU machine (with OMP_NUM_THREADS set to the cores to use)
#   N_4DMATCH, N_4DLOMATCH  pairs of the two synthetic datasets (default 1000 and 400, the model card's; smaller
#            values make a toy run, tests/diffpcr/test_train_script.py)
#   MAX_STEPS, VAL_LIMIT  optional: stop at this step of the lineage (the shipped weights are at 2232); validate
#            on at most this many pairs
#   CURVE    the learning-curve JSON appended to (default diffpcr/weights/diffpcr_small_curve.json; its .png beside)
#   WEIGHTS_OUT  the file EXPORT=1 replaces (default diffpcr/weights/diffpcr_small.pt)
#   EXPORT   1: replace diffpcr/weights/diffpcr_small.pt when RUN/best.pt validates better (default 0)
#   PIPELINE_PAIRS  the export's second test: the default pipeline on this many validation pairs with both files,
#            the candidate's mean EPE must not be higher (default 12; 0: IR + NFMR alone decide)
#   PIPELINE_EXTRA  more validation pairs (.npz with ground truth, space-separated) for that test, e.g. cactus views
set -euo pipefail

REPO=$(cd "$(dirname "$0")/.." && pwd)
RUN=${RUN:-$HOME/runs/diffpcr_small_gpu}
DATA=${DATA:-$REPO/DATA}
EPOCHS=${EPOCHS:-40}
LR_DECAY=${LR_DECAY:-0.95}
ROTATION_DEG=${ROTATION_DEG:-20}
ROTATION_PROB=${ROTATION_PROB:-0.5}
EMA_DECAY=${EMA_DECAY:-0.999}
GPUS=${GPUS:-1}
WORKERS=${WORKERS:-4}
SAVE_EVERY=${SAVE_EVERY:-200}
KEEP_EPOCHS=${KEEP_EPOCHS:-1}
DEVICE=${DEVICE:-cuda}
N_4DMATCH=${N_4DMATCH:-1000}
N_4DLOMATCH=${N_4DLOMATCH:-400}
MAX_STEPS=${MAX_STEPS:-}
VAL_LIMIT=${VAL_LIMIT:-}
CURVE=${CURVE:-diffpcr/weights/diffpcr_small_curve.json}
WEIGHTS_OUT=${WEIGHTS_OUT:-diffpcr/weights/diffpcr_small.pt}
EXPORT=${EXPORT:-0}
cd "$REPO"

. "$REPO/scripts/common.sh"
outside_repo RUN "$RUN" "$REPO" > /dev/null

# 1. Data: the model card's splits (nonrigid synth is seeded: the same pairs every time), then DATA/mix.
synth() {  # folder, then nonrigid synth's options: every split when the folder is new, else the missing ones
  local out=$1; shift
  if [ ! -d "$out" ]; then nonrigid synth --out "$out" "$@" --workers "$WORKERS"; return; fi
  for split in train val; do
    [ -d "$out/$split" ] || nonrigid synth --out "$out" "$@" --only-split "$split" --workers "$WORKERS"
  done
}
synth "$DATA/s4dm" --n "$N_4DMATCH" --preset 4dmatch --seed 100
synth "$DATA/s4dlo" --n "$N_4DLOMATCH" --preset 4dlomatch --seed 200 --no-bundled
if [ ! -d "$DATA/mix/train" ]; then
  mkdir -p "$DATA/mix/train"
  for d in s4dm s4dlo; do for sh in "$DATA/$d"/train/*/; do
    n=$(basename "$sh"); mkdir -p "$DATA/mix/train/${d#s}_$n"; ln -f "$sh"/*.npz "$DATA/mix/train/${d#s}_$n/"; done; done
fi
if [ ! -d "$DATA/mix/val" ]; then  # every 4th pair of the two val splits: the 35 validation pairs of the card
  mkdir -p "$DATA/mix/val"
  i=0
  for f in $(cd "$DATA" && find s4dm/val s4dlo/val -name "*.npz" | sort); do
    i=$((i + 1))
    if [ $((i % 4)) -eq 0 ]; then
      d=$(dirname "$f"); p=${d%%/*}; p=${p#s}
      mkdir -p "$DATA/mix/val/${p}_$(basename "$d")"; ln -f "$DATA/$f" "$DATA/mix/val/${p}_$(basename "$d")/"
    fi
  done
fi

# 2. Train: resume the run folder exactly, or continue the shipped weights with their schedule.
common=(--epochs "$EPOCHS" --device "$DEVICE" --workers "$WORKERS" --save-every "$SAVE_EVERY" --out "$RUN")
[ -n "$MAX_STEPS" ] && common+=(--max-steps "$MAX_STEPS")
[ "$KEEP_EPOCHS" = "1" ] && common+=(--keep-epochs)
[ -n "$VAL_LIMIT" ] && common+=(--val-limit "$VAL_LIMIT")
if [ -f "$RUN/last.pt" ]; then
  args=(--resume "$RUN/last.pt" "${common[@]}")
else
  args=(--config configs/diffpcr/small.yaml --init-weights diffpcr/weights/diffpcr_small.pt
        --resume-schedule-from-provenance --data "$DATA/mix" --val-data "$DATA/mix"
        --set train.lr_decay="$LR_DECAY" --set train.cache_preprocessing=true
        --set train.augment_rotation_deg="$ROTATION_DEG" --set train.augment_rotation_prob="$ROTATION_PROB"
        --set train.ema_decay="$EMA_DECAY" "${common[@]}")
fi
if [ "$GPUS" -gt 1 ]; then
  torchrun --standalone --nproc_per_node="$GPUS" -m diffpcr.train "${args[@]}"
else
  nonrigid train "${args[@]}"
fi

# 3. The curve beside the model card, then (EXPORT=1) the shipped weights, only when validation improves.
curve=(--json "$CURVE" --png "${CURVE%.json}.png")
if [ ! -f "$CURVE" ]; then
  python -m benchmarks.training_curve "${curve[@]}" --start-from diffpcr/weights/diffpcr_small.pt \
    --start-val-data "$DATA/mix" --start-set sampler.init=gaussian
fi
x=wall_hours; [ "$DEVICE" = "cpu" ] && x=cpu_hours
python -m benchmarks.training_curve "${curve[@]}" "$RUN" --x "$x"
if [ "$EXPORT" = "1" ]; then
  extra=()
  for f in ${PIPELINE_EXTRA:-}; do extra+=(--pipeline-extra "$f"); done
  python -m diffpcr.export "$RUN/best.pt" "$WEIGHTS_OUT" --set sampler.init=backbone \
    --only-if-better --val-data "$DATA/mix" ${VAL_LIMIT:+--val-limit "$VAL_LIMIT"} \
    --pipeline-pairs "${PIPELINE_PAIRS:-12}" "${extra[@]}"
fi
