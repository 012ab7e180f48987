#!/usr/bin/env bash
# Our spatially-variant operator H (Eq. 15) against PyLops' NonStationaryConvolve2D (numba,
# 2 threads) on the same problem, in one run: 512 x 512 frame, 15 x 15 PSF grid, 31 x 31 and
# 101 x 101 PSFs. Prints both medians and the ratio. Extra arguments go to pylops_sv.py.
#   benches/peers/compare_operator.sh [--quick]
set -euo pipefail
cd "$(dirname "$0")/../.."
venv=${PEERS_VENV:-/tmp/peers-venv}
if [ ! -x "$venv/bin/python" ]; then
  python3 -m venv "$venv"
  "$venv/bin/pip" install -q -r benches/peers/requirements.txt
fi
cargo bench --bench operator -- 'sv_conv_512_grid15/H_' >&2
"$venv/bin/python" benches/peers/pylops_sv.py --sizes 31,101 --no-rl "$@" > target/pylops_sv.json
python3 - <<'PY'
import json
peer = json.load(open("target/pylops_sv.json"))
def ours(k, boundary):
    path = f"target/criterion/sv_conv_512_grid15/H_k{k}_{boundary}/new/estimates.json"
    return json.load(open(path))["median"]["point_estimate"] / 1e6
print("| PSF size | svdeblur H, zero outside (ms) | svdeblur H, enlarged domain (ms) | pylops NonStationaryConvolve2D (ms) | ratio (pylops / svdeblur, zero outside) |")
print("|---|---|---|---|---|")
for k in ("31", "101"):
    frame, enlarged, theirs = ours(k, "Frame"), ours(k, "Enlarged"), peer["forward_ms"][k]
    print(f"| {k} x {k} | {frame:.1f} | {enlarged:.1f} | {theirs:.0f} | {theirs / frame:.0f}x |")
PY
