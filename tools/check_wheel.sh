#!/usr/bin/env bash
# Checks a built wheel the way a GPU cluster sees it: a fresh venv, no cargo/rustc on PATH, the
# wheel installed offline with --no-deps, then one op of each family run through the installed
# package (never this checkout's python/ tree nor another installed riskmm).
# The venv reuses the calling interpreter's installed torch/numpy (its site-packages, through a
# .pth file: tools/_venv.sh, which also works when $PYTHON is itself a virtual environment's), so
# nothing is downloaded; those must be importable by $PYTHON.
# Usage: tools/check_wheel.sh [WHEEL]   (default: the one dist/riskmm-*.whl)
# Prints "PASS check_wheel: ..." and exits 0, or exits non-zero.
set -euo pipefail
repo=$(cd "$(dirname "$0")/.." && pwd)
export PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_NO_INDEX=1
unset PYTHONPATH PYTHONHOME PYTHONSTARTUP

fail() { echo "FAIL check_wheel: $*" >&2; exit 1; }

if [[ $# -ge 1 ]]; then
    wheel=$1
else
    shopt -s nullglob
    wheels=("$repo"/dist/riskmm-*.whl)
    shopt -u nullglob
    [[ ${#wheels[@]} -eq 1 ]] ||
        fail "expected exactly one dist/riskmm-*.whl, found ${#wheels[@]}; pass the wheel path"
    wheel=${wheels[0]}
fi
[[ -f $wheel && $wheel == *.whl ]] || fail "not a wheel file: $wheel"
wheel=$(cd "$(dirname "$wheel")" && pwd)/$(basename "$wheel")

py="${PYTHON:-python3}"
py=$("$py" -c 'import sys; print(sys.executable)')
"$py" -c 'import numpy, torch' || fail "$py cannot import numpy and torch (the venv reuses them)"

work=$(mktemp -d "${TMPDIR:-/tmp}/riskmm-check-wheel.XXXXXX")
trap 'rm -rf "$work"' EXIT
venv="$work/venv"

# PATH without any directory that holds cargo or rustc (and without ~/.cargo/bin).
clean_path=""
IFS=: read -ra dirs <<<"$PATH"
for d in "${dirs[@]}"; do
    [[ -z $d || $d == */.cargo/bin || -x $d/cargo || -x $d/rustc ]] && continue
    clean_path="${clean_path:+$clean_path:}$d"
done
# shellcheck source=tools/_venv.sh
source "$repo/tools/_venv.sh"
make_check_venv "$py" "$venv"
export PATH="$venv/bin:$clean_path" VIRTUAL_ENV="$venv"
unset CARGO CARGO_HOME RUSTC RUSTUP_HOME RUSTUP_TOOLCHAIN
hash -r
if command -v cargo >/dev/null 2>&1 || command -v rustc >/dev/null 2>&1; then
    fail "cargo/rustc still on PATH: $(command -v cargo rustc | tr '\n' ' ')"
fi
echo "== no cargo/rustc on PATH; venv $venv ($("$venv/bin/python" --version))"

# Run from an empty directory with -I (no cwd / PYTHONPATH / user site on sys.path).
cd "$work"
"$venv/bin/python" -I -m pip install -q --no-deps --no-index --ignore-installed "$wheel"
"$venv/bin/python" -I -c 'import numpy, torch' || fail "the venv cannot see $py's numpy / torch"

"$venv/bin/python" -I - "$wheel" <<'EOF'
import math
import os
import sys

import torch

import riskmm
import riskmm._core
from riskmm import ops

venv = os.path.realpath(sys.prefix)
for mod in (riskmm, riskmm._core):
    where = os.path.realpath(mod.__file__)
    if not where.startswith(venv + os.sep):
        sys.exit(f"FAIL check_wheel: {mod.__name__} imported from {where}, not from the venv {venv}")

torch.manual_seed(0)

# voxel family
pts = torch.rand(2000, 4) * torch.tensor([40.0, 40.0, 4.0, 1.0]) - torch.tensor([0.0, 20.0, 3.0, 0.0])
cfg = dict(voxel_size=(0.5, 0.5, 4.0), pc_range=(0.0, -20.0, -3.0, 40.0, 20.0, 1.0))
v, c, n = ops.voxelize(pts, max_points=8, max_voxels=4000, **cfg)
assert v.shape[1:] == (8, 4) and c.shape[1] == 3 and int(n.sum()) > 0, (v.shape, c.shape)
vt, ct, nt = ops.voxelize_torch(pts, max_points=8, max_voxels=4000, **cfg)
assert torch.equal(v, vt) and torch.equal(c, ct) and torch.equal(n, nt), "voxelize != torch twin"
dc, pv = ops.voxelize_dynamic(pts, **cfg)
dct, pvt = ops.voxelize_dynamic_torch(pts, **cfg)
assert torch.equal(dc, dct) and torch.equal(pv, pvt), "voxelize_dynamic != torch twin"

# MPC family
b, t = 2, 6
f64 = torch.float64
x0 = torch.tensor([[0.0, 5.0, 0.5, 0.0], [0.0, 3.0, -0.2, 0.05]], dtype=f64)
Q = torch.eye(4, dtype=f64).expand(b, t, 4, 4).clone()
R = (0.1 * torch.eye(2, dtype=f64)).expand(b, t, 2, 2).clone()
g = torch.zeros(b, t, 4, dtype=f64)
h = torch.zeros(b, t, 2, dtype=f64)
v_ref = torch.full((b, t), 5.0, dtype=f64)
wb = torch.full((b,), 2.7, dtype=f64)
x, u, status = ops.mpc_solve(x0, Q, R, g, h, v_ref, wb, dt=0.5, return_status=True)
assert x.shape == (b, t, 4) and u.shape == (b, t, 2) and int(status.max()) == 0, status
xt, ut = ops.mpc_solve_torch(x0, Q, R, g, h, v_ref, wb, dt=0.5)
assert torch.allclose(x, xt, atol=1e-6) and torch.allclose(u, ut, atol=1e-6), "mpc != torch twin"

# geometry family
a = torch.tensor([[0.0, 0.0, 4.0, 2.0, 0.0]], dtype=f64)
bb = torch.tensor([[0.0, 0.0, 4.0, 2.0, 0.0], [1.0, 0.0, 4.0, 2.0, 0.0]], dtype=f64)
iou = ops.box_iou_bev(a, bb)
assert torch.allclose(iou, torch.tensor([[1.0, 0.6]], dtype=f64), atol=1e-12), iou
steps = torch.arange(t, dtype=f64)
ego = torch.stack([5.0 * steps * 0.5, torch.zeros(t, dtype=f64), torch.zeros(t, dtype=f64)], -1)[None]
agents = torch.tensor([12.0, 0.0, 0.0], dtype=f64).expand(1, 1, t, 3).clone()
ttc, lateral = ops.time_to_collision(
    ego,
    torch.tensor([[4.0, 2.0]], dtype=f64),
    agents,
    torch.tensor([[[4.0, 2.0]]], dtype=f64),
    torch.ones(1, 1, t, dtype=torch.bool),
    dt=0.5,
    horizon=2.0,
)
assert ttc.shape == (1, 1, t) and math.isinf(ttc[0, 0, 0]), ttc
assert abs(float(ttc[0, 0, 1]) - 1.1) < 1e-6, ttc  # gap 12 - 2.5 - 4 = 5.5 m at 5 m/s
assert float(lateral.abs().max()) == 0.0, lateral

# LiDAR family
pose = torch.eye(4, dtype=f64)
pose[2, 3] = 1.8
boxes = torch.tensor([[10.0, 0.0, 0.8, 4.0, 2.0, 1.6, 0.0]])
scan, hit = ops.raycast_lidar(
    pose, ops.uniform_beams(16, -15.0, 5.0), 360, 50.0, boxes, return_hit_index=True
)
assert scan.shape[1] == 4 and scan.shape[0] == hit.shape[0] > 0, scan.shape
assert bool((hit == 0).any()) and bool((hit == -1).any()), "expected box and ground hits"

print(
    f"PASS check_wheel: {os.path.basename(sys.argv[1])} on Python {sys.version.split()[0]} "
    f"(riskmm {getattr(riskmm, '__version__', '?')} from {os.path.dirname(riskmm.__file__)}; "
    f"voxelize {tuple(v.shape)}, voxelize_dynamic {tuple(dc.shape)}, mpc_solve {tuple(x.shape)}, "
    f"box_iou_bev, time_to_collision {float(ttc[0, 0, 1]):.3f}s, raycast_lidar {scan.shape[0]} pts)"
)
EOF
