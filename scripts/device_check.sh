#!/usr/bin/env bash
# The GPU check: the product's own benchmarks at OpenVLA-7B shapes on one CUDA device, one JSON
# summary on stdout (docs/DEVICE.md). Every step runs under its own timeout inside one overall
# budget, and reports ok, failed (with the error) or skipped (with why); a failed step does not
# stop the others.
#
#   bash scripts/device_check.sh [--bundle DIR]     # on the GPU machine (scripts/device_bundle.sh)
#   bash scripts/device_check.sh --dry-run          # the same steps, tiny shapes, CPU (make test)
#
# Options: --bin FILE (the vla-rl binary; default BUNDLE/vla-rl, else and in a dry run without
# --bundle target/release/vla-rl),
# --python FILE (default python3 on the device, .venv/bin/python in a dry run), --work DIR
# (scratch; the 7B checkpoint is 15 GB), --budget S (all steps together; default 420),
# --out FILE (also write the summary there).
set -uo pipefail

ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
DRY=0
BUNDLE="$ROOT/.device"
BUNDLE_GIVEN=0
BIN=""
PY=""
WORK=""
OUT_FILE=""
BUDGET=420
while [ $# -gt 0 ]; do
    case "$1" in
        --dry-run) DRY=1 ;;
        --bundle) BUNDLE=$(cd "$2" && pwd) || exit 2; BUNDLE_GIVEN=1; shift ;;
        --bin) BIN=$2; shift ;;
        --python) PY=$2; shift ;;
        --work) WORK=$2; shift ;;
        --budget) BUDGET=$2; shift ;;
        --out) OUT_FILE=$2; shift ;;
        -h|--help) sed -n '2,14p' "$0"; exit 0 ;;
        *) echo "device_check.sh: unknown argument $1 (see --help)" >&2; exit 2 ;;
    esac
    shift
done

# The bundle's binary, except in a dry run without --bundle (then this checkout's build).
if [ -z "$BIN" ]; then
    if [ -x "$BUNDLE/vla-rl" ] && { [ "$DRY" = 0 ] || [ "$BUNDLE_GIVEN" = 1 ]; }; then
        BIN="$BUNDLE/vla-rl"
    else
        BIN="$ROOT/target/release/vla-rl"
    fi
fi
if [ "$DRY" = 1 ]; then
    # Tiny shapes on the CPU, through the same commands and options as the GPU run.
    : "${PY:=$ROOT/.venv/bin/python}"
    DEVICE=cpu MODEL=tiny HYPER=hypervla-tiny BATCHES=1,2 REPS=1 ACTOR_REPS=1 SAMPLES=4 BACKEND=gloo
    GRADS=1194753 GRADS_NAME=tiny-lora
    : "${WORK:=$(mktemp -d)}"
else
    : "${PY:=python3}"
    DEVICE=cuda MODEL=openvla-7b HYPER=hypervla-paper BATCHES=1,16,64 REPS=3 ACTOR_REPS=5 SAMPLES=4 BACKEND=nccl
    GRADS=81635585 GRADS_NAME=7b-lora
    : "${WORK:=${TMPDIR:-/tmp}/vla-rl-device-check}"
fi
mkdir -p "$WORK/steps"
WORK=$(cd "$WORK" && pwd)
STEPS="$WORK/steps"
rm -f "$STEPS"/*

# The device's own torch provides libtorch (the binary's rpath names this machine's wheel);
# the bundle's lib/ the libpython3.11 the binary is linked with (never initialised by the
# model commands). A missing torch is reported by the `environment` step.
TORCH_LIB=$("$PY" -c 'import os, torch; print(os.path.join(os.path.dirname(torch.__file__), "lib"))' 2>/dev/null)
LIBS="$TORCH_LIB"
[ -d "$BUNDLE/lib" ] && LIBS="$BUNDLE/lib:$LIBS"
export LD_LIBRARY_PATH="$LIBS${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
export VLA_RL_VENV="${VLA_RL_VENV:-$ROOT/.venv}" PYTHONUNBUFFERED=1

START=$(date +%s)
DEADLINE=$((START + BUDGET))
HAVE_SMI=0
command -v nvidia-smi > /dev/null 2>&1 && HAVE_SMI=1

# step NAME TIMEOUT_S CMD...: runs CMD with its stdout/stderr in steps/NAME.{out,err}, under
# min(TIMEOUT_S, what is left of the budget); records rc and seconds in steps/NAME.status,
# and (CUDA, nvidia-smi present) the largest GPU memory in use while it ran in steps/NAME.smi.
step() {
    local name=$1 limit=$2
    shift 2
    local left=$((DEADLINE - $(date +%s) - 5))
    if [ "$left" -lt 15 ]; then
        echo "skipped no time left in the ${BUDGET} s budget" > "$STEPS/$name.status"
        return
    fi
    [ "$limit" -gt "$left" ] && limit=$left
    echo "device_check: $name (timeout ${limit} s)" >&2
    local smi_pid=""
    if [ "$HAVE_SMI" = 1 ] && [ "$DEVICE" != cpu ]; then
        nvidia-smi --query-gpu=memory.used --format=csv,noheader,nounits -lms 200 > "$STEPS/$name.smi" 2> /dev/null &
        smi_pid=$!
    fi
    local t0 rc
    t0=$(date +%s.%N)
    timeout -k 10 "$limit" "$@" > "$STEPS/$name.out" 2> "$STEPS/$name.err"
    rc=$?
    [ -n "$smi_pid" ] && kill "$smi_pid" 2> /dev/null && wait "$smi_pid" 2> /dev/null
    echo "ran $rc $t0 $(date +%s.%N) $limit" > "$STEPS/$name.status"
}

skip() { echo "skipped $2" > "$STEPS/$1.status"; }

# What the machine and the binary are: the GPU, the device's torch, the loader's view of the
# binary (a "not found" library fails every Rust step).
step environment 60 "$PY" -c '
import json, os, subprocess, sys
import torch
ldd = subprocess.run(["ldd", sys.argv[1]], capture_output=True, text=True).stdout
print(json.dumps({
    "python": sys.version.split()[0], "torch": torch.__version__,
    "cuda_available": torch.cuda.is_available(),
    "gpu": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
    "gpu_memory_gib": round(torch.cuda.get_device_properties(0).total_memory / 2**30, 1) if torch.cuda.is_available() else None,
    "binary": sys.argv[1], "binary_mb": round(os.path.getsize(sys.argv[1]) / 1e6, 1),
    "libraries_not_found": [l.split()[0] for l in ldd.splitlines() if "not found" in l],
    "libtorch": os.path.join(os.path.dirname(torch.__file__), "lib"),
}))' "$BIN"

CK="$WORK/checkpoint-$MODEL"
step checkpoint 120 "$BIN" init-model --config "$MODEL" --dtype bf16 --out "$CK" --force

# Batched greedy sampling of the Rust model (full vocabulary, as upstream predict_action; and
# the RL actor's 256-row head) against HF generate on the same bf16 weights and inputs.
step decode 200 "$BIN" bench decode --configs "$CK" --batches "$BATCHES" --reps "$REPS" \
    --device "$DEVICE" --dtype bf16 --python "$PY" --json "$STEPS/decode.json"

# One PPO minibatch update of the trainer (LoRA r 32 on the LLM and the LM head, the critic,
# AdamW), on SAMPLES samples the policy acted on, twice: the first pays for the warm-up.
step ppo_update 150 "$BIN" dist-check ppo-step --out "$WORK/ppo-step" --init "$CK" --device "$DEVICE" \
    --lora-rank 32 --samples "$SAMPLES" --steps 2 --no-weights --json "$STEPS/ppo_update.json"

# OpenVLA (the checkpoint above, the RL actor) vs HyperVLA (paper scale) per env step.
step actor 110 "$BIN" bench actor --pairs "$CK:$HYPER" --batches 1,8 --reps "$ACTOR_REPS" \
    --device "$DEVICE" --json "$STEPS/actor.json"
rm -rf "$CK" "$WORK/ppo-step"

# A 1-process group under torchrun, all-reducing known tensors and one optimiser step's
# gradients (the 7B LoRA r 32 adapters and critic: 81,635,585 floats; a dry run: the tiny
# policy's), from the device's own Python.
cat > "$WORK/allreduce.json" << EOF
{"reps": 10, "bucket_bytes": 26214400, "device": "$DEVICE", "backend": "$BACKEND",
 "cases": [{"name": "one", "sizes": [1]}, {"name": "$GRADS_NAME", "sizes": [$GRADS]}]}
EOF
step allreduce 90 "$PY" -m torch.distributed.run --standalone --nproc-per-node 1 \
    "$ROOT/benches/baseline/allreduce_torch.py" --spec "$WORK/allreduce.json"

# The trainer's own route (torch.distributed inside the binary's embedded Python 3.11).
if [ "$DRY" = 1 ]; then
    step allreduce_embedded 90 "$PY" -m torch.distributed.run --standalone --nproc-per-node 1 --no-python \
        "$BIN" dist-check ppo-step --out "$WORK/ppo-step-dist" --samples 4 --no-weights \
        --json "$STEPS/allreduce_embedded.json"
else
    skip allreduce_embedded "the binary embeds Python 3.11, whose torch.distributed would have to import a Python 3.11 torch (~2 GB); the device has Python 3.12's: the allreduce step ran NCCL from that Python instead"
fi

# Two PPO iterations of the tiny config with the model on the device: needs the envs (MuJoCo,
# numpy) importable by the binary's embedded Python 3.11.
if [ "$DRY" = 1 ]; then
    step ppo_tiny 150 "$BIN" train --set 'tasks="tabletop_goal/lift_blue_can"' \
        --set "runs_dir=\"$WORK/runs\"" --set 'run_name="device-check"' --set "model.device=\"$DEVICE\"" \
        --set env.num_envs=2 --set env.workers=1 --set env.image_size=64 --set demos.episodes_per_task=1 \
        --set sft.steps=0 --set ppo.iterations=2 --set ppo.rollout_steps=8 --set ppo.minibatch_size=8 \
        --set ppo.advantage='"gae"' --set ppo.critic_warmup_iterations=0 --set eval.episodes_per_task=1
else
    skip ppo_tiny "the envs need MuJoCo and numpy for the binary's Python 3.11 (its stdlib ~10 MB zipped, numpy ~16 MB and mujoco ~7 MB wheels, PyOpenGL and gymnasium, EGL) beside the 17 MB bundle: over the ~60 MB that travels with room to spare, so not bundled"
fi

"$PY" "$ROOT/scripts/device_summary.py" --steps "$STEPS" --dry-run "$DRY" --device "$DEVICE" \
    --model "$MODEL" --hyper "$HYPER" --budget "$BUDGET" --started "$START" --out "$OUT_FILE"
