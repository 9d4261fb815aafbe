#!/usr/bin/env bash
# Every check a Diff-PCR candidate must pass before it replaces diffpcr/weights/diffpcr_small.pt, in one resumable
# command that never writes into the repository (diffpcr/weights/diffpcr_small.md, docs/DIFFPCR.md "Long training
# over many runs"):
#
#   CAND=/work/runs/small_cpu/best.pt STAGE=/work/runs/check_e30 scripts/check_candidate.sh
#
# Stages, in order, each skipped when STAGE/<stage>.done exists (so a rerun after a stop goes on where it was; the
# gate's pipeline test and the results page also reuse their finished rows from PIPELINE_CACHE and RESULTS_CACHE):
#   gate      python -m diffpcr.export --only-if-better: the candidate (with the inference settings it would ship with,
#             sampler.init=$INIT) against a copy of the shipped file on the same validation pairs, IR + NFMR, then the
#             default pipeline on PIPELINE_PAIRS validation pairs and the four validation cactus views (mean EPE).
#             A candidate it keeps out ends the run: STAGE/verdict says "kept".
#   variants  nonrigid bench --only variants --weights: units and poses of cactus5 -> cactus13 (docs/EVALUATION.md);
#             a failed check ends the run ("vetoed: variants ...").
#   tables    python -m benchmarks.validation_tables matcher --weights: the start and threshold rows of the model card
#             (validation pairs only), to choose the start again before shipping.
#   results   nonrigid bench --results --weights: the whole results page into STAGE/docs (its rows in RESULTS_CACHE).
#   large     nonrigid bench --only large --weights: the 1.35 M-vertex case.
#   rotation  python -m benchmarks.rotation --weights: IR against the rotation between the views.
# At the end STAGE/diffpcr_small.pt is the file to ship and STAGE/verdict says "passed"; copying it and the pages
# into the repository, and updating the card, is left to the person shipping it.
#
# Settings (environment):
#   CAND      the candidate checkpoint (a `nonrigid train` best.pt / last.pt); copied to STAGE/candidate.pt once, so
#             a training run that goes on writing it does not change what is checked
#   STAGE     the folder of this check (required; must be outside the repository)
#   DATA      data root holding s4dm, s4dlo and mix (default the repository's DATA)
#   VAL_DATA  the gate's validation pairs (default $DATA/mix)
#   TESTDATA  the shared real data (default ../shared/testdata beside the repository); without its cactus meshes
#             the gate runs without the cactus views
#   SHIPPED   the file the candidate must beat (default diffpcr/weights/diffpcr_small.pt)
#   INIT      the reverse process's start stored with the candidate (default backbone, the shipped setting)
#   PIPELINE_PAIRS  the gate's pipeline test pairs (default 12; 0: IR + NFMR alone decide)
#   PIPELINE_CACHE  the finished rows of that test (default STAGE/pipeline_cache); point several checks against
#             the same shipped file at one folder and the shipped file's rows are fitted once
#   VAL_LIMIT optional: the gate validates on at most this many pairs (a toy run)
#   STAGES    the stages to run (default "gate variants tables results large rotation")
#   REPEATS   seeds of variants and large (default 3); PAIRS, CACTUS_PAIRS: the results page (default 12 and 6)
#   JOBS      2: after the gate, two lanes at once (variants, the 4dlomatch rows of the results page, large | tables,
#             the other sections' rows, rotation), then the page rendered from the cache; for two cores, with
#             OMP_NUM_THREADS=1 (default 1: one stage after another)
#   RESULTS_CACHE  the results page's finished rows (default STAGE/results_cache); shared by several checks, the
#             rows that do not depend on the weights (chamfer-only, CPD, Lepard's file) are fitted once
set -euo pipefail

REPO=$(cd "$(dirname "$0")/.." && pwd)
: "${CAND:?set CAND to the candidate checkpoint}"
: "${STAGE:?set STAGE to a folder outside the repository}"
DATA=${DATA:-$REPO/DATA}
VAL_DATA=${VAL_DATA:-$DATA/mix}
TESTDATA=${TESTDATA:-$REPO/../shared/testdata}
SHIPPED=${SHIPPED:-diffpcr/weights/diffpcr_small.pt}
INIT=${INIT:-backbone}
PIPELINE_PAIRS=${PIPELINE_PAIRS:-12}
VAL_LIMIT=${VAL_LIMIT:-}
STAGES=${STAGES:-gate variants tables results large rotation}
REPEATS=${REPEATS:-3}
PAIRS=${PAIRS:-12}
CACTUS_PAIRS=${CACTUS_PAIRS:-6}
JOBS=${JOBS:-1}
cd "$REPO"

. "$REPO/scripts/common.sh"
stage_abs=$(outside_repo STAGE "$STAGE" "$REPO") || exit 2
[ -f "$CAND" ] || { echo "error: $CAND: candidate checkpoint not found" >&2; exit 2; }
mkdir -p "$stage_abs"
STAGE=$stage_abs
PIPELINE_CACHE=$(outside_repo PIPELINE_CACHE "${PIPELINE_CACHE:-$STAGE/pipeline_cache}" "$REPO") || exit 2
RESULTS_CACHE=$(outside_repo RESULTS_CACHE "${RESULTS_CACHE:-$STAGE/results_cache}" "$REPO") || exit 2
WEIGHTS=$STAGE/diffpcr_small.pt
[ -f "$SHIPPED" ] || { echo "error: $SHIPPED: shipped weights not found" >&2; exit 2; }
shipped_sha=$(sha256sum "$SHIPPED" | cut -d' ' -f1)
if [ ! -f "$STAGE/candidate.pt" ]; then
  cp "$CAND" "$STAGE/candidate.pt.tmp" && mv "$STAGE/candidate.pt.tmp" "$STAGE/candidate.pt"
  cp "$SHIPPED" "$STAGE/shipped.pt"
  echo "$shipped_sha" > "$STAGE/shipped.sha256"
fi
[ "$(cat "$STAGE/shipped.sha256")" = "$shipped_sha" ] || {
  echo "error: $STAGE was started against another shipped file (sha256 $(cat "$STAGE/shipped.sha256")); use a new STAGE" >&2
  exit 2; }

verdict() { echo "$1" > "$STAGE/verdict"; echo "check_candidate: $1"; }
wanted() { case " $STAGES " in *" $1 "*) return 0 ;; *) return 1 ;; esac; }
done_or_run() { [ -f "$STAGE/$1.done" ] && { echo "check_candidate: $1 already done"; return 1; }; return 0; }
mark() { date -u +%FT%TZ > "$STAGE/$1.done"; }
weights_are_candidate() { [ -f "$WEIGHTS" ] && [ "$(sha256sum "$WEIGHTS" | cut -d' ' -f1)" != "$shipped_sha" ]; }

# the gate: the file in place is a copy of the shipped one; it is replaced only when the candidate is better
if wanted gate && done_or_run gate; then
  cp "$STAGE/shipped.pt" "$WEIGHTS"
  extra=()
  if [ -f "$TESTDATA/cactus/cactus6.ply" ]; then  # the validation cactus views of docs/DIFFPCR.md, seeds 100-103
    mkdir -p "$STAGE/views"
    seed=100
    for poses in "6 11" "7 14" "15 18" "9 17"; do
      set -- $poses
      view=$STAGE/views/cactus$1_$2.npz
      [ -f "$view" ] || nonrigid convert meshes "$TESTDATA/cactus/cactus$1.ply" "$TESTDATA/cactus/cactus$2.ply" \
        --views --preset 4dmatch --seed "$seed" --extent 1.5 --out "$view" --quiet
      extra+=(--pipeline-extra "$view")
      seed=$((seed + 1))
    done
  else
    echo "check_candidate: no $TESTDATA/cactus: the gate runs without the cactus views" >&2
  fi
  python -m diffpcr.export "$STAGE/candidate.pt" "$WEIGHTS" --set sampler.init="$INIT" --only-if-better \
    --val-data "$VAL_DATA" ${VAL_LIMIT:+--val-limit "$VAL_LIMIT"} --pipeline-pairs "$PIPELINE_PAIRS" \
    --pipeline-cache "$PIPELINE_CACHE" "${extra[@]}" | tee "$STAGE/gate.log"
  mark gate
fi
[ -f "$STAGE/gate.done" ] || { echo "error: the gate has not run in $STAGE (add gate to STAGES)" >&2; exit 2; }
if ! weights_are_candidate; then
  verdict "kept: the candidate does not pass the export's gate (gate.log); the shipped file stays"
  exit 0
fi

# each stage function marks its stage done only when its command succeeds (set -e does not act inside the lanes'
# && lists, so the test is explicit) and returns the command's status
run_variants() {
  if wanted variants && done_or_run variants; then
    nonrigid bench --only variants --repeats "$REPEATS" --weights "$WEIGHTS" --out "$STAGE/variants" \
      --cache "$STAGE/variants_cache" --testdata "$TESTDATA" --quiet > /dev/null && mark variants
  fi
}
run_tables() {
  if wanted tables && done_or_run tables; then
    python -m benchmarks.validation_tables matcher --data "$DATA/s4dm" --data "$DATA/s4dlo" --weights "$WEIGHTS" \
      --out "$STAGE/validation.json" && mark tables
  fi
}
results_page() {  # $1: the page's folder; further arguments go to bench (--sections for a lane's share)
  local out=$1
  shift
  nonrigid bench --results --testdata "$TESTDATA" --weights "$WEIGHTS" --data-4dmatch "$DATA/s4dm" \
    --data-4dlomatch "$DATA/s4dlo" --pairs "$PAIRS" --steps-list 20,50 --cactus-pairs "$CACTUS_PAIRS" --out "$out" \
    --cache "$RESULTS_CACHE" "$@"
}
run_results() {
  if wanted results && done_or_run results; then
    results_page "$STAGE/docs" && mark results
  fi
}
results_rows() {  # a lane's share of the results page: its sections' rows into RESULTS_CACHE (the page is a scratch)
  if wanted results && [ ! -f "$STAGE/results.done" ]; then
    results_page "$STAGE/results_parts/$1" --sections "$1"
  fi
}
run_large() {
  if wanted large && done_or_run large; then
    nonrigid bench --only large --repeats "$REPEATS" --weights "$WEIGHTS" --out "$STAGE/large" --testdata "$TESTDATA" \
      --quiet > /dev/null && mark large
  fi
}
run_rotation() {
  if wanted rotation && done_or_run rotation; then
    python -m benchmarks.rotation --data "$DATA/s4dm" --pairs 6 --axes 2 --weights "$WEIGHTS" \
      --out "$STAGE/rotation_ir.json" --png "$STAGE/rotation_ir.png" && mark rotation
  fi
}

if [ "$JOBS" -gt 1 ]; then
  # two lanes of about equal length; the results page's rows split by section (they share RESULTS_CACHE, whose
  # appends are locked), then the sequence below finds every stage done but the page, which it renders from the cache
  echo "check_candidate: two lanes (STAGE/lane_a.log, STAGE/lane_b.log)"
  ( run_variants && results_rows 4dlomatch && run_large ) > "$STAGE/lane_a.log" 2>&1 &
  lane_a=$!
  ( run_tables && results_rows 4dmatch,cactus,moose && run_rotation ) > "$STAGE/lane_b.log" 2>&1 &
  lane_b=$!
  failed_lanes=""
  wait "$lane_a" || failed_lanes="$failed_lanes lane_a"
  wait "$lane_b" || failed_lanes="$failed_lanes lane_b"
  if [ -n "$failed_lanes" ]; then
    echo "error: a lane failed:$failed_lanes (see $STAGE/<lane>.log); a rerun goes on from the finished stages" >&2
    exit 1
  fi
fi

run_variants
if [ -f "$STAGE/variants.done" ]; then
  failed=$(python -c "import json,sys; v=json.load(open(sys.argv[1]))['variants']
print('SKIPPED' if 'skipped' in v else ','.join(x.replace(' ', '_') for x in v['failed']))" "$STAGE/variants/bench.json")
  if [ "$failed" = "SKIPPED" ]; then
    verdict "incomplete: variants were skipped (no cactus meshes under $TESTDATA)"
    exit 1
  elif [ -n "$failed" ]; then
    verdict "vetoed: variants $failed fail their check ($STAGE/variants/bench.json)"
    exit 0
  fi
fi
run_tables
run_results
run_large
run_rotation
for s in $STAGES; do
  [ -f "$STAGE/$s.done" ] || { verdict "incomplete: stage $s has not finished"; exit 1; }
done
verdict "passed: $STAGE/diffpcr_small.pt (sha256 $(sha256sum "$WEIGHTS" | cut -c1-12)) passed: $STAGES"
