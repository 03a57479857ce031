#!/usr/bin/env bash
# Builds what scripts/device_check.sh needs on a GPU machine without Rust into one folder
# (default .device/, ignored by git; docs/DEVICE.md):
#   vla-rl                    the release binary, stripped (no debug info)
#   lib/libpython3.11.so.1.0  the libpython it is linked with, stripped: the loader needs it to
#                             start the binary at all; the model commands never initialise
#                             Python, so no standard library comes along
# libtorch is not bundled: the device's torch wheel (the same 2.11.0 build) provides it.
set -euo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
OUT=${1:-$ROOT/.device}
cd "$ROOT"
export LIBTORCH=${LIBTORCH:-$ROOT/.venv/torch} PYO3_PYTHON=${PYO3_PYTHON:-$ROOT/.venv/bin/python}
cargo build --release --bin vla-rl
mkdir -p "$OUT/lib"
cp target/release/vla-rl "$OUT/vla-rl"
strip "$OUT/vla-rl"
# The build interpreter's own libpython (what pyo3 compiled against), else the one the loader
# finds here.
NEEDED=$(readelf -d target/release/vla-rl | sed -n 's/.*Shared library: \[\(libpython[^]]*\)\]/\1/p')
LIBPY="$("$PYO3_PYTHON" -c 'import sysconfig; print(sysconfig.get_config_var("LIBDIR"))')/$NEEDED"
[ -f "$LIBPY" ] || LIBPY=$(ldd target/release/vla-rl | awk '/libpython/ {print $3}')
cp -L "$LIBPY" "$OUT/lib/"
chmod u+w "$OUT/lib/"*
strip "$OUT/lib/"libpython*
echo "bundle $OUT:"
du -h "$OUT/vla-rl" "$OUT/lib/"*
du -sh "$OUT"
echo "libraries the binary needs:"
readelf -d "$OUT/vla-rl" | sed -n 's/.*Shared library: \[\(.*\)\]/  \1/p'
