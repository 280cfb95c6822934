#!/usr/bin/env python3
"""Independent reference for `incise volume import` (PyPI nibabel + numpy), for
nodes/cli/tests/volume.rs.

    volume_check.py make DIR              # gm/wm/csf probability maps, oblique affine, in DIR
    volume_check.py expect DIR MIN F M    # what argmax(min) → downsample F → crop(margin M) gives
    volume_check.py header FILE           # a written label volume as nibabel reads it
"""
import json, sys
import numpy as np
import nibabel as nib


def affine():
    # 1.5 × 2 × 2.5 mm voxels, rotated 30° about z, offset: an oblique scan
    c, s = np.cos(np.pi / 6), np.sin(np.pi / 6)
    r = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    a = np.eye(4)
    a[:3, :3] = r @ np.diag([1.5, 2.0, 2.5])
    a[:3, 3] = [-40.0, 12.5, 7.0]
    return a


def make(d):
    rng = np.random.default_rng(7)
    shape = (21, 24, 17)
    x, y, z = np.meshgrid(*[np.arange(n) for n in shape], indexing="ij")
    r = np.sqrt(((x - 10) / 6.0) ** 2 + ((y - 12) / 7.0) ** 2 + ((z - 8) / 4.5) ** 2)
    noise = lambda: rng.uniform(0, 0.25, shape)
    wm = np.clip(1.0 - r, 0, 1) + noise()
    gm = np.exp(-((r - 0.8) / 0.2) ** 2) + noise()
    csf = np.exp(-((r - 1.1) / 0.15) ** 2) + noise()
    # a speck far from the rest, which --largest-component removes
    wm[0:2, 0:2, 0:2] = 2.0
    for name, m in (("gm", gm), ("wm", wm), ("csf", csf)):
        nib.save(nib.Nifti1Image(m.astype(np.float32), affine()), f"{d}/{name}.nii.gz")


def expect(d, vmin, f, margin):
    maps = [nib.load(f"{d}/{n}.nii.gz").get_fdata() for n in ("gm", "wm", "csf")]
    stack = np.stack(maps)
    best = np.argmax(stack, axis=0)  # first map wins ties, as incise does
    lab = np.where(stack.max(axis=0) >= vmin, best + 1, 0).astype(np.int64)
    # majority vote over f³ blocks (partial blocks at the far edges vote with what they have);
    # ties: tissue before empty, then the lower label
    sh = [int(np.ceil(n / f)) for n in lab.shape]
    out = np.zeros(sh, dtype=np.int64)
    for i in range(sh[0]):
        for j in range(sh[1]):
            for k in range(sh[2]):
                blk = lab[i * f:(i + 1) * f, j * f:(j + 1) * f, k * f:(k + 1) * f].ravel()
                counts = np.bincount(blk, minlength=4)
                top = counts.max()
                winners = [l for l in range(len(counts)) if counts[l] == top]
                tissue = [l for l in winners if l != 0]
                out[i, j, k] = tissue[0] if tissue else 0
    # largest 6-connected component of tissue
    from collections import deque
    comp = -np.ones(out.shape, dtype=np.int64)
    sizes = []
    for start in zip(*np.nonzero(out)):
        if comp[start] >= 0:
            continue
        cid, q, n = len(sizes), deque([start]), 0
        comp[start] = cid
        while q:
            p = q.popleft(); n += 1
            for ax in range(3):
                for dd in (-1, 1):
                    nb = list(p); nb[ax] += dd; nb = tuple(nb)
                    if 0 <= nb[ax] < out.shape[ax] and out[nb] != 0 and comp[nb] < 0:
                        comp[nb] = cid; q.append(nb)
        sizes.append(n)
    keep = int(np.argmax(sizes))
    removed = int(((out != 0) & (comp != keep)).sum())
    out[(out != 0) & (comp != keep)] = 0
    nz = np.array(np.nonzero(out))
    lo = np.maximum(nz.min(axis=1) - margin, 0)
    hi = np.minimum(nz.max(axis=1) + margin, np.array(out.shape) - 1)
    crop = out[lo[0]:hi[0] + 1, lo[1]:hi[1] + 1, lo[2]:hi[2] + 1]
    # the affine of the result: voxel (i, j, k) of the crop is block (lo + i …) of f³ voxels,
    # whose centre is at source index f·(lo + i) + (f − 1)/2
    a = affine()
    scale = np.eye(4); scale[:3, :3] *= f; scale[:3, 3] = (f - 1) / 2.0 + f * lo
    na = a @ scale
    labels, counts = np.unique(crop[crop != 0], return_counts=True)
    print(json.dumps({
        "dims": list(crop.shape),
        "spacing_mm": [float(np.linalg.norm(na[:3, c])) for c in range(3)],
        "affine_mm": na[:3].tolist(),
        "label_counts": {str(int(l)): int(c) for l, c in zip(labels, counts)},
        "removed": removed,
    }))


def header(path):
    img = nib.load(path)
    data = np.asarray(img.dataobj)
    labels, counts = np.unique(data[data != 0], return_counts=True)
    print(json.dumps({
        "dims": list(data.shape),
        "affine_mm": img.affine[:3].tolist(),
        "zooms_mm": [float(z) for z in img.header.get_zooms()[:3]],
        "label_counts": {str(int(l)): int(c) for l, c in zip(labels, counts)},
    }))


if __name__ == "__main__":
    cmd = sys.argv[1]
    if cmd == "make":
        make(sys.argv[2])
    elif cmd == "expect":
        expect(sys.argv[2], float(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5]))
    else:
        header(sys.argv[2])
