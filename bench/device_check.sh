#!/usr/bin/env bash
# The GPU check: one run on a machine with one NVIDIA GPU (H100 class), under 8 minutes, one JSON file.
#
#   bash bench/device_check.sh [--output FILE] [--dry-run] [--preset tiny|demo] [--dataset DIR]
#                              [--workdir DIR] [--budget SECONDS] [--sections NAME...] [--keep]
#
# Sections, in this order (each in its own process under `timeout`; a failure or a timeout is recorded in the
# JSON and the next section runs; a section that needs the prepared folder is skipped if preparing failed):
#   environment  the device, driver, torch / CUDA / cuDNN versions, CPUs, threads, the commit;
#   cuda_tests   the tests whose skip marks name CUDA (found in tests/ by bench/device_check.py), with pytest:
#                passed / failed / skipped counts (all skipped without a GPU);
#   train        bench/bench_train.py: steps / s and images / s of train.py's step at confs/train_paper.yaml's
#                scale (batch 24 at 640 x 480, AMP fp16 + GradScaler) over 50 steps after 5 warm-up steps;
#   prepare      bench/device_prepare.py: a generated preset (--preset, default demo) through the pipeline's
#                database steps and its VA + PR row with an untrained RenderNet (what the two benches read);
#   build        python -m hloc_rendernet.build_virtual_db of 500 virtual views (a dense sampling around the
#                scans, --no_validate, --max_views) on copies of the database files: seconds per view, and the
#                extrapolation to InLoc's 5,556 views against the paper-scale target (under 10 minutes);
#   localization bench/bench_localization.py on the GPU (Baseline, VA, VA + PR per query);
#   rendernet    bench/bench_rendernet.py (a virtual view: render + RenderNet + sampling, on the CPU and GPU).
# --sections runs only those named (the others are recorded as skipped, "not selected").
# --budget (default 450 s) bounds the whole run: each section gets the smaller of its own limit and what is
# left. --dry-run is the same scripts and functions with small numbers (the tiny preset's DUC1 level cutouts and
# one query, 4 views built, 2 training steps of batch 2 at 96 x 64, no AMP on a CPU), a couple of minutes on a CPU.
# The JSON: {"dry_run", "budget_s", "total_seconds", "environment", "sections": {name: {"status": ok | failed |
# timeout | skipped, "rc", "seconds", "limit_s", "result", "log_tail"}}, "summary"}; the section logs go to
# OUTPUT without .json + "_logs/". Default output: $OUT/device_check.json where $OUT is set, else
# ./device_check.json. The exit status is 0 when the JSON was written, whatever the sections gave.
set -euo pipefail

ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$ROOT"
DRY=0
OUTPUT=""
WORK=""
DATASET=""
PRESET=""
BUDGET=450
KEEP=0
ONLY=""
while (($#)); do
    case "$1" in
        --dry-run) DRY=1 ;;
        --output) OUTPUT=$2; shift ;;
        --workdir) WORK=$2; shift ;;
        --dataset) DATASET=$2; shift ;;
        --preset) PRESET=$2; shift ;;
        --budget) BUDGET=$2; shift ;;
        --keep) KEEP=1 ;;
        --sections) while (($# > 1)) && [[ $2 != --* ]]; do ONLY="$ONLY $2"; shift; done ;;
        -h|--help) sed -n '2,/^set -euo/p' "$0" | sed '$d; s/^# \{0,1\}//'; exit 0 ;;
        *) echo "device_check.sh: unknown option $1 (see --help)" >&2; exit 2 ;;
    esac
    shift
done
if [[ -z "$OUTPUT" ]]; then
    OUTPUT=${OUT:+$OUT/device_check.json}
    OUTPUT=${OUTPUT:-./device_check.json}
fi
mkdir -p "$(dirname "$OUTPUT")"
OUTPUT=$(cd "$(dirname "$OUTPUT")" && pwd)/$(basename "$OUTPUT")
LOGS="${OUTPUT%.json}_logs"
rm -rf "$LOGS" && mkdir -p "$LOGS"
CLEAN=0
if [[ -z "$WORK" ]]; then
    WORK=$(mktemp -d "${TMPDIR:-/tmp}/device_check.XXXXXX")
    [[ $KEEP == 1 ]] || CLEAN=1
fi
mkdir -p "$WORK"
WORK=$(cd "$WORK" && pwd)
SEC="$WORK/sections"
mkdir -p "$SEC"
PY=${PYTHON:-python}
export PYTHONPATH="$ROOT${PYTHONPATH:+:$PYTHONPATH}"
export PYTHONUNBUFFERED=1
export MPLBACKEND=Agg

# Threads: one in a dry run (CI's shared cores), else up to 8 (torch's intra-op threads for the CPU parts; more
# only adds contention with the data work); the caller's OMP_NUM_THREADS wins.
CPUS=$(nproc 2>/dev/null || echo 1)
if [[ $DRY == 1 ]]; then DEFAULT_THREADS=1; else DEFAULT_THREADS=$((CPUS < 8 ? CPUS : 8)); fi
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-$DEFAULT_THREADS}
export MKL_NUM_THREADS=${MKL_NUM_THREADS:-$OMP_NUM_THREADS}
THREADS=$OMP_NUM_THREADS

if [[ $DRY == 1 ]]; then
    PRESET=${PRESET:-tiny}
    PREPARE_ARGS=(--floors DUC1 --level_only --max_queries 1 --num_retrieved 3
                  --virtual_yaws 0 60 120 180 240 300 --render_max_size 160 --workers 1)
    TRAIN_ARGS=(--steps 2 --warmup 1 --batch_size 2 --image_size 96 64 --distinct 2)
    BUILD_VIEWS=4
    LOC_ARGS=(--num_queries 1)
    RN_ARGS=(--sizes native --views 1 --reps 1)
    LIMITS=(environment=60 cuda_tests=90 train=120 prepare=240 build=120 localization=150 rendernet=120)
else
    PRESET=${PRESET:-demo}
    PREPARE_ARGS=(--workers "$CPUS" --num_retrieved 20)
    TRAIN_ARGS=(--steps 50 --warmup 5)
    BUILD_VIEWS=500
    LOC_ARGS=(--num_queries 10)
    RN_ARGS=(--sizes 640x480 native --views 2 --reps 3)
    LIMITS=(environment=30 cuda_tests=60 train=75 prepare=210 build=90 localization=60 rendernet=45)
fi
declare -A LIMIT
for kv in "${LIMITS[@]}"; do LIMIT[${kv%%=*}]=${kv#*=}; done
if [[ -n "$DATASET" ]]; then
    PREPARE_ARGS+=(--dataset "$(cd "$DATASET" && pwd)")
else
    PREPARE_ARGS+=(--preset "$PRESET")
fi

START=$(date +%s)
DEADLINE=$((START + BUDGET))
RESERVE=10  # seconds kept for writing the JSON

children_cpu() {  # FILE: user + system CPU seconds of this shell's finished children (`times`, second line)
    tail -n 1 "$1" | awk '{ s = 0; for (i = 1; i <= 2; i++) { split($i, p, "m"); s += p[1] * 60 + p[2] }
                            printf "%.3f", s }'
}

# run_section NAME COMMAND...: COMMAND under timeout (the smaller of the section's limit and what is left of the
# budget), its output in LOGS/NAME.log; "status rc seconds limit cpu_seconds" in SEC/NAME.meta.
run_section() {
    local name=$1
    shift
    local now left limit rc=0 t0 t1 c0 c1 status
    if [[ -n "$ONLY" && " $ONLY " != *" $name "* ]]; then
        skip_section "$name" "not selected (--sections$ONLY)"
        return 0
    fi
    now=$(date +%s)
    left=$((DEADLINE - now - RESERVE))
    limit=${LIMIT[$name]}
    ((limit <= left)) || limit=$left
    if ((limit < 5)); then
        echo "skipped 0 0 0 0 out of time (budget ${BUDGET} s)" > "$SEC/$name.meta"
        echo "== $name: skipped, out of time" >&2
        return 0
    fi
    echo "== $name (limit ${limit} s)" >&2
    times > "$WORK/.times0"  # in this shell: a $(...) subshell would count its own children only
    t0=$(date +%s.%N)
    DEVICE_CHECK_LIMIT=$limit timeout --kill-after=10 "$limit" "$@" > "$LOGS/$name.log" 2>&1 || rc=$?
    t1=$(date +%s.%N)
    times > "$WORK/.times1"
    c0=$(children_cpu "$WORK/.times0")
    c1=$(children_cpu "$WORK/.times1")
    case $rc in
        0) status=ok ;;
        124|137) status=timeout ;;
        *) status=failed ;;
    esac
    echo "$status $rc $(awk -v a="$t0" -v b="$t1" 'BEGIN {printf "%.3f", b - a}') $limit" \
        "$(awk -v a="$c0" -v b="$c1" 'BEGIN {printf "%.3f", b - a}')" > "$SEC/$name.meta"
    echo "== $name: $status (rc $rc)" >&2
}

skip_section() {  # skip_section NAME REASON
    echo "skipped 0 0 0 0 $2" > "$SEC/$1.meta"
    echo "== $1: skipped ($2)" >&2
}

assemble() {
    "$PY" -m bench.device_check assemble --sections "$SEC" --logs "$LOGS" --output "$OUTPUT" \
        --dry_run "$DRY" --budget "$BUDGET" --start "$START" --preset "$PRESET"
}

# The JSON is written whatever happens below (an unexpected error of this script included: set -e ends it here).
finish() {
    local rc=$?
    trap - EXIT
    assemble || { echo "device_check.sh: could not write $OUTPUT" >&2; rc=1; }
    if ((rc != 0)); then echo "device_check.sh: stopped early (exit $rc); the JSON has what ran" >&2; fi
    [[ $CLEAN == 1 ]] && rm -rf "$WORK"
    exit "$rc"
}
trap finish EXIT

# -- the sections -------------------------------------------------------------------------------------

run_section environment "$PY" -m bench.device_check environment --json "$SEC/environment.json" \
    --threads "$THREADS"

run_section cuda_tests "$PY" -m bench.device_check cuda_tests --json "$SEC/cuda_tests.json" \
    --junit "$WORK/cuda_tests.xml" --tests tests

run_section train "$PY" -m bench.bench_train "${TRAIN_ARGS[@]}" --threads "$THREADS" --json "$SEC/train.json"

PREP="$WORK/prepared"
run_section prepare "$PY" -m bench.device_prepare --outputs "$PREP" "${PREPARE_ARGS[@]}"
# what the later sections read: the checkpoint, copies of the database files for the build (it writes into
# them), the cutout poses recovered once
BUILD="$WORK/build"
prepared() {
    [[ $(cut -d' ' -f1 "$SEC/prepare.meta") == ok ]] || return 1
    cp "$PREP/prepare.json" "$SEC/prepare.json"
    CKPT=$("$PY" -c 'import json, sys; print(json.load(open(sys.argv[1]))["checkpoint"])' "$PREP/prepare.json")
    mkdir -p "$BUILD" "$WORK/bench_rendernet"
    cp "$PREP"/feats-xfeat-n4096-r640.h5 "$PREP"/global-feats-xfeat-vlad.h5 "$PREP"/global-feats-xfeat-vlad-model.npz \
        "$PREP"/inloc-cutout-poses.json "$BUILD"/
    cp "$PREP/inloc-cutout-poses.json" "$WORK/bench_rendernet/"
    cat > "$BUILD/virtual_views.yaml" <<'EOF'
# dense sampling for a build of many views (device_check.sh): every 10 degrees, 4 directions, not validated
distance: 1.0
directions: [front, back, left, right]
yaws: [0, 10, 20, 30, 40, 50, 60, 70, 80, 90, 100, 110, 120, 130, 140, 150, 160, 170, 180, 190, 200, 210, 220, 230,
       240, 250, 260, 270, 280, 290, 300, 310, 320, 330, 340, 350]
floors: {}
EOF
}
if prepared; then
    run_section build "$PY" -m bench.device_check build --dataset "$PREP/dataset" --workdir "$BUILD" \
        --checkpoint "$CKPT" --views "$BUILD_VIEWS" --json "$SEC/build.json"
    run_section localization "$PY" -m bench.bench_localization --outputs "$PREP" --dataset "$PREP/dataset" \
        --checkpoint "$CKPT" --threads "$THREADS" "${LOC_ARGS[@]}" --json "$SEC/localization.json"
    run_section rendernet "$PY" -m bench.bench_rendernet --run "$PREP" --data "$PREP/dataset" --threads "$THREADS" \
        "${RN_ARGS[@]}" --no_memory --workdir "$WORK/bench_rendernet" --json "$SEC/rendernet.json"
else
    for s in build localization rendernet; do skip_section "$s" "prepare did not succeed"; done
fi
