#!/usr/bin/env bash
# `make bench`: runs every benchmark of the project and writes docs/BENCHMARKS.md (or $1) from
# benches/report/BENCHMARKS.template.md: the template's prose, and in place of each `@@name@@`
# line the markdown that a command wrote with `--out` (preceded by the command itself), so that
# every number in the document comes from a command shown next to it.
#
# Run it on an otherwise idle machine. BENCH_THREADS (default 1) is the intra-op thread count of
# every benchmark, Rust and Python alike: on a 2-core machine shared with anything else,
# libtorch's OpenMP workers spin-wait for a busy core and multi-threaded timings mean nothing
# (docs/BENCHMARKS.md, "Action decoding").
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
out="${1:-docs/BENCHMARKS.md}"
bin="${VLA_RL_BIN:-target/release/vla-rl}"
python="${VLA_RL_VENV:-.venv}/bin/python"
threads="${BENCH_THREADS:-1}"
template="benches/report/BENCHMARKS.template.md"
export MUJOCO_GL="${MUJOCO_GL:-egl}" PYOPENGL_PLATFORM="${PYOPENGL_PLATFORM:-egl}"
[ -x "$bin" ] || { echo "bench: no $bin (run \`make build\` first)" >&2; exit 1; }
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
started=$(date +%s)
load() { cut -d' ' -f1-3 /proc/loadavg; }
load_start="$(load)"

# Runs one benchmark: `section NAME CMD...` writes the command and then what CMD wrote to its
# `--out` into $tmp/NAME.md. The command is shown with the binary as `vla-rl`.
section() {
  local name="$1"; shift
  echo "[bench] $name: $*" >&2
  local t0=$(date +%s)
  "$@" --out "$tmp/$name.out.md" >&2
  {
    printf '```sh\n%s\n```\n\n' "$(echo "$*" | sed "s#^$bin#vla-rl#")"
    cat "$tmp/$name.out.md"
    printf "\n(this command: %s s)\n" "$(( $(date +%s) - t0 ))"
  } >"$tmp/$name.md"
}

if [ -n "${BENCH_QUICK:-}" ]; then
  # A smoke run of this script (seconds of benchmarking, meaningless figures): BENCH_QUICK=1.
  section decode "$bin" bench decode --configs tiny --batches 2 --reps 1 --threads "$threads"
  section update "$bin" bench update --configs tiny --batches 4 --reps 1 --threads "$threads"
  section sft "$bin" bench sft --batch 4 --steps 2 --reps 1 --threads "$threads"
  section envs "$bin" envs bench --tasks tabletop_40 --workers 1,2 --envs 2 --steps 5 --image-size 64
  section rollout "$bin" bench rollout --envs 2 --steps 2 --warmup 1 --threads "$threads" --baseline
else
  section decode "$bin" bench decode --configs tiny,small --batches 1,16,64 --threads "$threads"
  section update "$bin" bench update --configs tiny --batches 64 --reps 5 --threads "$threads"
  section sft "$bin" bench sft --steps 30 --reps 10 --threads "$threads"
  section envs "$bin" envs bench --tasks tabletop_40 --workers 1,2 --envs 32 --steps 100 --image-size 64
  section rollout "$bin" bench rollout --tasks tabletop_40 --envs 32 --workers 2 --image-size 64 \
    --steps 200 --warmup 5 --threads "$threads" --baseline
fi
# Real LIBERO (needs `make libero`): the engine on libero_spatial at OpenVLA's protocol, 1 and 2
# workers; seconds per env creation and per step, so few envs and steps.
if "$python" -c 'import sys; from vla_rl_envs import libero; sys.exit(0 if libero.available()[0] else 1)' 2>/dev/null; then
  if [ -n "${BENCH_QUICK:-}" ]; then
    section libero "$bin" envs bench --tasks libero_spatial --workers 1 --envs 1 --steps 2 --image-size 224
  else
    section libero "$bin" envs bench --tasks libero_spatial --workers 1,2 --envs 2 --steps 20 --image-size 224
  fi
else
  echo "_Not measured: LIBERO is not set up here (\`make libero\`)._" >"$tmp/libero.md"
fi
# HyperVLA vs OpenVLA: `vla-rl bench actor` (written separately); until it exists, a note.
if "$bin" bench actor --help 2>/dev/null | grep -q -- '--out'; then
  if [ -n "${BENCH_QUICK:-}" ]; then
    section actor "$bin" bench actor --pairs tiny:hypervla-tiny --batches 1 --reps 1 --threads "$threads"
  else
    section actor "$bin" bench actor --threads "$threads"
  fi
else
  echo "_Not measured yet: this section is written by \`vla-rl bench actor\`, which this build of \`vla-rl\` does not have._" >"$tmp/actor.md"
fi

if [ -n "${BENCH_QUICK:-}" ]; then
  section serve "$bin" bench serve --seconds 1 --threads "$threads"
else
  section serve "$bin" bench serve --clients 1,16 --seconds 10 --threads "$threads"
fi

# PPO at 1 and 2 ranks (torchrun, Gloo): minutes, so not in the quick sitting.
if [ -z "${BENCH_QUICK:-}" ]; then
  section ranks bash scripts/bench_ranks.sh
else
  echo "_Not measured in the quick sitting (\`bash scripts/bench_ranks.sh\`)._" >"$tmp/ranks.md"
fi

# Machine and software, written last so that the load average covers the whole sitting.
versions="$("$python" - <<'PY'
import importlib
out = []
for name in ["torch", "transformers", "timm", "gymnasium", "mujoco", "numpy"]:
    try:
        out.append(f"{name} {importlib.import_module(name).__version__}")
    except Exception as e:  # a missing package is reported, not fatal
        out.append(f"{name} unavailable ({type(e).__name__})")
print(", ".join(out))
PY
)"
commit="$(git rev-parse --short HEAD 2>/dev/null || echo unknown)"
git diff --quiet HEAD -- . ":(exclude)$out" 2>/dev/null || commit="$commit + uncommitted changes"
{
  echo "- date: $(date -u '+%Y-%m-%d %H:%M UTC'); commit: $commit"
  echo "- CPU: $(lscpu | sed -n 's/^Model name: *//p' | head -1), $(nproc) cores ($(lscpu | sed -n 's/^Thread(s) per core: *//p') thread(s) per core); memory: $(free -g | awk '/^Mem:/ {print $2}') GiB"
  echo "- load average (1, 5, 15 min): $load_start at the start, $(load) at the end"
  echo "- $(rustc --version 2>/dev/null || echo 'rustc unknown'); Python: $versions"
  echo "- intra-op threads: $threads (Rust and Python alike); whole run: $(( $(date +%s) - started )) s"
} >"$tmp/machine.md"

# The template with each `@@name@@` line replaced by $tmp/name.md.
{
  echo "<!-- Written by \`make bench\` (scripts/bench.sh) from $template: edit that, not this file. -->"
  echo
  while IFS= read -r line || [ -n "$line" ]; do
    if [[ "$line" =~ ^@@([a-z_]+)@@$ ]]; then
      cat "$tmp/${BASH_REMATCH[1]}.md"
    else
      printf '%s\n' "$line"
    fi
  done <"$template"
} >"$tmp/BENCHMARKS.md"
mv "$tmp/BENCHMARKS.md" "$out"
echo "[bench] written: $out ($(( $(date +%s) - started )) s)" >&2
