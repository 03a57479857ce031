#!/usr/bin/env bash
# Optional, for one test only: TensorFlow (CPU) as the reference of the OpenVLA LIBERO image
# (envs/tests/test_openvla_image.py; envs/README.md, "Evaluation protocol"). OpenVLA's evaluation
# preprocesses with TensorFlow; this project reimplements those steps without it, and the parity
# test against the real thing runs only where this was set up (skipped, naming `make tf-reference`,
# elsewhere: not part of `make test`). ~274 MB download, 1.3 GB on disk, about a minute on 2 cores.
# Installed with --no-deps into its own folder under the cache, never into .venv: nothing of the
# main environment (numpy 2.2.6, protobuf, h5py) changes, and the test puts the folder on sys.path.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cache="${VLA_RL_CACHE:-$HOME/.cache/vla-rl}"
python="$root/.venv/bin/python"
[ -x "$python" ] || { echo "[setup_tf_reference] error: run \`make setup\` first" >&2; exit 1; }
pyver="$("$python" -c 'import sys; print("%d.%d" % sys.version_info[:2])')"
# tensorflow-cpu and the import-time dependencies the main environment lacks (absl-py, protobuf,
# grpcio, six, termcolor, packaging, typing_extensions come from it).
packages=(
  tensorflow-cpu==2.21.0 flatbuffers==26.12.11 gast==0.7.0 google_pasta==0.2.0 opt_einsum==3.4.0
  ml_dtypes==0.7.0 wrapt==2.5.2 astunparse==1.6.3 requests==2.34.2 charset_normalizer==3.5.3
  idna==3.22 urllib3==2.8.1 certifi==2026.10.19.post1
)
dir="$cache/tf-reference-py$pyver-$(printf '%s\n' "${packages[@]}" | sha256sum | cut -c1-12)"
if [ ! -f "$dir/.complete" ]; then
  echo "[setup_tf_reference] installing ${packages[0]} into $dir (~274 MB download)" >&2
  rm -rf "$dir"; mkdir -p "$dir"
  "$python" -m pip install -q --progress-bar off --no-deps --target "$dir/site-packages" -c "$root/requirements.txt" \
    "${packages[@]}"
  touch "$dir/.complete"
fi
echo "$dir/site-packages" >"$cache/tf-reference-py$pyver.path"
echo "[setup_tf_reference] ready: $dir/site-packages" >&2
