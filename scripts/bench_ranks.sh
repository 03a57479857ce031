#!/usr/bin/env bash
# PPO at 1 and 2 ranks with the same global batch: the main job's RL iterations of the tiny
# policy run once as a single process and once under `torchrun --nproc-per-node 2` (Gloo on
# loopback), each rank stepping half the envs. On a 2-core machine this shows the data-parallel
# path's overhead, not a speed-up (both ranks share the same 2 cores). Writes a markdown table
# to `--out FILE` (what scripts/bench.sh expects), or to stdout.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
out=/dev/stdout
while [ $# -gt 0 ]; do
  case "$1" in
    --out) out="$2"; shift 2 ;;
    *) echo "bench_ranks: unknown argument $1 (expected --out FILE)" >&2; exit 2 ;;
  esac
done
bin="${VLA_RL_BIN:-target/release/vla-rl}"
python="${VLA_RL_VENV:-.venv}/bin/python"
iterations=6
export MUJOCO_GL="${MUJOCO_GL:-egl}" PYOPENGL_PLATFORM="${PYOPENGL_PLATFORM:-egl}"
[ -x "$bin" ] || { echo "bench_ranks: no $bin (run \`make build\` first)" >&2; exit 1; }
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
sets=(--set 'tasks="tabletop_goal/lift_blue_can"' --set "runs_dir=\"$tmp\"" --set env.num_envs=16
  --set env.workers=1 --set env.image_size=64 --set demos.episodes_per_task=2 --set sft.steps=0
  --set "ppo.iterations=$iterations" --set ppo.rollout_steps=37 --set 'ppo.advantage="gae"'
  --set ppo.minibatch_size=64 --set ppo.critic_warmup_iterations=0 --set eval.episodes_per_task=1)

"$bin" "${sets[@]}" --set 'run_name="ranks1"' >"$tmp/ranks1.log" 2>&1 \
  || { cat "$tmp/ranks1.log" >&2; exit 1; }
"$python" -m torch.distributed.run --standalone --nproc-per-node 2 --no-python \
  "$bin" "${sets[@]}" --set 'run_name="ranks2"' >"$tmp/ranks2.log" 2>&1 \
  || { grep -v "^ *File\|^    " "$tmp/ranks2.log" | grep -i "error" | head -5 >&2; exit 1; }

# From a rank's log: seconds per iteration after the first (the cumulative time printed at the
# end of each iteration line, to the second), and the median rollout env-steps/s (every rank's
# env steps over the rollout's time: the printed rate is already global).
summary() {
  local lines
  lines="$(grep -E '^ +it +[0-9]+/' "$1")" || { echo "bench_ranks: no iterations in $1" >&2; exit 1; }
  [ "$(wc -l <<<"$lines")" -eq "$iterations" ] || { echo "bench_ranks: not $iterations iterations in $1" >&2; exit 1; }
  local secs rate
  secs="$(awk -v n="$iterations" '{ t[NR] = $(NF-1) } END { printf "%.2f", (t[n] - t[1]) / (n - 1) }' <<<"$lines")"
  rate="$(awk '{ for (i = 1; i < NF; i++) if ($(i+1) == "env-steps/s") print $i }' <<<"$lines" | sort -n \
    | awk '{ r[NR] = $1 } END { printf "%.1f", (r[int((NR+1)/2)] + r[int(NR/2)+1]) / 2 }')"
  echo "$secs $rate"
}
read -r t1 r1 <<<"$(summary "$tmp/ranks1.log")"
read -r t2 r2 <<<"$(summary "$tmp/ranks2/logs/rank-0.log")"
{
  echo "CPU: $(lscpu | sed -n 's/^Model name: *//p' | head -1), $(nproc) cores; load average after: $(cut -d' ' -f1-3 /proc/loadavg)"
  echo
  echo "| ranks | envs per rank | s per PPO iteration (after the first) | rollout env-steps/s, all ranks (median) |"
  echo "|---:|---:|---:|---:|"
  echo "| 1 | 16 | $t1 | $r1 |"
  echo "| 2 | 8 | $t2 | $r2 |"
} >"$out"
