#!/usr/bin/env bash
# Builds the release wheel(s) into dist/: a manylinux2014 (glibc >= 2.17) x86_64 wheel that
# installs with plain `pip install` on machines without a Rust toolchain (GPU clusters).
# The bindings use CPython's stable ABI (pyo3 `abi3-py310`, see crates/riskmm_core/Cargo.toml),
# so the one wheel, `riskmm-<version>-cp310-abi3-manylinux_2_17_x86_64.manylinux2014_x86_64.whl`,
# serves CPython 3.10 and newer.
#
# Needs cargo/rustc here (not on the machines that install the wheel); installs maturin and
# ziglang (zig is the linker that targets glibc 2.17) with pip into $PYTHON if they are missing.
# Usage: tools/build_wheels.sh [extra maturin build args]; then tools/check_wheel.sh.
set -euo pipefail
cd "$(dirname "$0")/.."
export PIP_DISABLE_PIP_VERSION_CHECK=1

py="${PYTHON:-python3}"
py=$("$py" -c 'import sys; print(sys.executable)')

if ! "$py" -m maturin --version >/dev/null 2>&1; then
    echo "== installing maturin into $py"
    "$py" -m pip install -q "maturin>=1.7,<2"
fi
if ! "$py" -c 'import ziglang' >/dev/null 2>&1; then
    echo "== installing ziglang into $py"
    "$py" -m pip install -q ziglang
fi
# maturin (cargo-zigbuild) runs `<python> -m ziglang`; point it at the interpreter that has it.
export CARGO_ZIGBUILD_PYTHON_PATH="$py"

echo "== $("$py" -m maturin --version), zig $("$py" -m ziglang version)"
mkdir -p dist
rm -f dist/riskmm-*.whl
"$py" -m maturin build --release --zig --compatibility manylinux2014 --out dist "$@"

echo "== built:"
ls -l dist/riskmm-*.whl
