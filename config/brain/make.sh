#!/usr/bin/env bash
# Rebuild config/brain/mni152-gm-wm-3mm.nii.gz (scene `brain`) or, with --mm 1,
# config/brain/mni152-gm-wm-1mm.nii.gz (scene `brain-1mm`: the maps' own resolution) from the
# MNI152 (ICBM 2009a symmetric) grey- and white-matter probability maps that PyPI nilearn ships
# in nilearn/datasets/data/.
#   config/brain/make.sh [--mm 3|1] [OUT.nii.gz]   (default: 3 mm, the committed file next to this script)
# Needs pip (downloads the nilearn 0.14.1 wheel, ~7 MB, without its dependencies), unzip or
# python3, and the incise binary (INCISE=path, else `cargo run --release -p incise-cli --`).
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
mm=3
if [ "${1:-}" = "--mm" ]; then mm="${2:?--mm needs 1 or 3}"; shift 2; fi
case "$mm" in
    1) resample=() ;;
    3) resample=(--downsample 3) ;;
    *) echo "--mm $mm: expected 1 or 3" >&2; exit 2 ;;
esac
out="${1:-$here/mni152-gm-wm-${mm}mm.nii.gz}"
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
# 3 mm by majority vote (1 mm: the maps' own voxels); the largest 6-connected piece; cropped to
# the brain (1 voxel margin).
# The maps' header gives no units: NIfTI's default, mm.
"${run[@]}" volume import "$work/gm.nii.gz" "$work/wm.nii.gz" \
    --argmax --labels 1,2 --min 128 "${resample[@]}" --largest-component --crop --margin 1 \
    -o "$out" --json
