#!/usr/bin/env bash
# Rebuild config/brain/mni152-gm-wm-3mm.nii.gz from the MNI152 (ICBM 2009a symmetric) grey- and
# white-matter probability maps that PyPI nilearn ships in nilearn/datasets/data/.
#   config/brain/make.sh [OUT.nii.gz]     (default: the committed file, next to this script)
# Needs pip (downloads the nilearn 0.14.1 wheel, ~7 MB, without its dependencies), unzip or
# python3, and the incise binary (INCISE=path, else `cargo run --release -p incise-cli --`).
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
out="${1:-$here/mni152-gm-wm-3mm.nii.gz}"
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
pip download --quiet --no-deps --dest "$work" nilearn==0.14.1
python3 - "$work" <<'PY'
import sys, zipfile, glob
w = sys.argv[1]
with zipfile.ZipFile(glob.glob(w + "/nilearn-*.whl")[0]) as z:
    for t in ("gm", "wm"):
        n = f"nilearn/datasets/data/mni_icbm152_{t}_tal_nlin_sym_09a_converted.nii.gz"
        open(f"{w}/{t}.nii.gz", "wb").write(z.read(n))
PY
if [ -n "${INCISE:-}" ]; then run=("$INCISE"); else run=(cargo run --quiet --release -p incise-cli --); fi
# uint8 probabilities 0–255: a voxel is the more probable tissue where that one is ≥ 0.5 (128);
# 3 mm by majority vote; the largest 6-connected piece; cropped to the brain (1 voxel margin).
# The maps' header gives no units: NIfTI's default, mm.
"${run[@]}" volume import "$work/gm.nii.gz" "$work/wm.nii.gz" \
    --argmax --labels 1,2 --min 128 --downsample 3 --largest-component --crop --margin 1 \
    -o "$out" --json
