#!/usr/bin/env bash
# Idempotent set-up: system packages for offscreen EGL rendering, the pinned Python environment
# (cached outside the clone, keyed by requirements.txt), and this clone's thin `.venv` on top of it.
# A second run takes a second or two. Override the cache location with VLA_RL_CACHE.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cache="${VLA_RL_CACHE:-$HOME/.cache/vla-rl}"
python="${VLA_RL_BASE_PYTHON:-python3}"
log() { printf '[setup] %s\n' "$*" >&2; }

# 1. EGL + Mesa (llvmpipe) for MuJoCo's offscreen renderer on a machine without a GPU.
missing=()
for pkg in libegl1 libgl1 libgl1-mesa-dri libglx-mesa0; do
  dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || missing+=("$pkg")
done
if ((${#missing[@]})); then
  log "installing ${missing[*]} (Debian)"
  sudo_cmd=""; [ "$(id -u)" = 0 ] || sudo_cmd="sudo"
  $sudo_cmd apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $sudo_cmd apt-get install -y -qq "${missing[@]}" >/dev/null
fi

# 1b. A TrueType font for the PNG figures of crates/plot (text via pure-Rust ab_glyph, which reads
#     a .ttf at run time; crates/plot/src/lib.rs lists the paths it tries).
if [ ! -f /usr/share/fonts/truetype/dejavu/DejaVuSans.ttf ] && [ -z "${VLA_RL_PLOT_FONT:-}" ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    log "installing fonts-dejavu-core (Debian) for the plots' text"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq fonts-dejavu-core >/dev/null
  else
    log "no DejaVuSans.ttf: figures need a font; run \`sudo apt-get install fonts-dejavu-core\` or set VLA_RL_PLOT_FONT=/path/to/font.ttf"
  fi
fi

# 2. The cached environment: one per (python version, requirements.txt).
pyver="$("$python" -c 'import sys; print("%d.%d" % sys.version_info[:2])')"
key="$( (echo "$pyver"; cat "$root/requirements.txt") | sha256sum | cut -c1-16)"
base="$cache/venv-py$pyver-$key"
if [ ! -f "$base/.complete" ]; then
  log "creating the Python environment in $base (first time: ~5 GB download, a few minutes)"
  rm -rf "$base"; mkdir -p "$cache"
  "$python" -m venv "$base"
  "$base/bin/python" -m pip install -q --upgrade pip setuptools wheel
  "$base/bin/python" -m pip install --progress-bar off -r "$root/requirements.txt"
  touch "$base/.complete"
fi

# 3. This clone's `.venv`: a small venv whose site-packages points at the cached one (a .pth line)
#    and holds the editable install of `envs/`, so two clones never fight over one editable link.
venv="$root/.venv"
site="$venv/lib/python$pyver/site-packages"
if [ ! -f "$site/_vla_rl_base.pth" ] || [ "$(cat "$site/_vla_rl_base.pth")" != "$base/lib/python$pyver/site-packages" ]; then
  log "creating $venv on top of $base"
  rm -rf "$venv"
  "$python" -m venv --without-pip "$venv"
  echo "$base/lib/python$pyver/site-packages" >"$site/_vla_rl_base.pth"
fi
# libtorch for tch (LIBTORCH in .cargo/config.toml): the wheel's package folder has include/ and lib/.
ln -sfn "$base/lib/python$pyver/site-packages/torch" "$venv/torch"
if ! "$venv/bin/python" -c 'import vla_rl_envs, sys; sys.exit(0 if vla_rl_envs.__file__.startswith(sys.argv[1]) else 1)' "$root/envs" 2>/dev/null; then
  log "installing envs/ (editable) into $venv"
  "$venv/bin/python" -m pip install -q --no-deps --no-build-isolation -e "$root/envs"
fi
