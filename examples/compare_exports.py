"""Compare two exported run folders A and B: are they the same export?

Every file under A and B is compared byte for byte (symlinks by target; ``submaps/``,
``run.log`` and ``run.json`` are skipped: the pipeline writes those, not the export). For a
COLMAP model whose files differ, the models are read with pycolmap and compared by content
(cameras, image names and poses, keypoints, points3D xyz / colour / tracks), so the report says
what differs. ``report.html`` and ``summary.json`` name the output folder, so export both runs
into the same folder path (copy the first away) when comparing those.

Usage::

    python examples/bench_export.py RUN /tmp/x --repeat 1 && cp -a /tmp/x /tmp/a   # old code
    python examples/bench_export.py RUN /tmp/x --repeat 1                          # new code
    python examples/compare_exports.py /tmp/a /tmp/x

Exit status 0 when everything is identical, 1 otherwise.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np

SKIP = {"submaps", "run.log", "run.json"}


def _entries(root: Path) -> dict[str, Path]:
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        rel_dir = Path(dirpath).relative_to(root)
        dirnames[:] = [d for d in dirnames if not (rel_dir == Path(".") and d in SKIP)
                       and not os.path.islink(os.path.join(dirpath, d))]
        for name in filenames + [d for d in os.listdir(dirpath) if os.path.islink(os.path.join(dirpath, d))
                                 and os.path.isdir(os.path.join(dirpath, d))]:
            rel = rel_dir / name
            if rel.parts[0] not in SKIP:
                out[str(rel)] = Path(dirpath) / name
    return out


def _same_file(a: Path, b: Path) -> bool:
    if a.is_symlink() or b.is_symlink():
        return a.is_symlink() and b.is_symlink() and os.readlink(a) == os.readlink(b)
    if a.stat().st_size != b.stat().st_size:
        return False
    with open(a, "rb") as fa, open(b, "rb") as fb:
        while True:
            x, y = fa.read(1 << 20), fb.read(1 << 20)
            if x != y:
                return False
            if not x:
                return True


def compare_models(a: Path, b: Path) -> list[str]:
    """Differences between two COLMAP models (empty: same content)."""
    import pycolmap

    ra, rb = pycolmap.Reconstruction(str(a)), pycolmap.Reconstruction(str(b))
    diffs = []
    if set(ra.cameras) != set(rb.cameras):
        diffs.append(f"camera ids {sorted(ra.cameras)} vs {sorted(rb.cameras)}")
    for cid in set(ra.cameras) & set(rb.cameras):
        ca, cb = ra.cameras[cid], rb.cameras[cid]
        if (ca.model.name, ca.width, ca.height) != (cb.model.name, cb.width, cb.height) or \
                not np.array_equal(ca.params, cb.params):
            diffs.append(f"camera {cid}: {ca.model.name} {list(ca.params)} vs {cb.model.name} {list(cb.params)}")
    if set(ra.images) != set(rb.images):
        diffs.append(f"{len(ra.images)} vs {len(rb.images)} images")
    bad_pose = bad_kp = 0
    for iid in set(ra.images) & set(rb.images):
        ia, ib = ra.images[iid], rb.images[iid]
        if ia.name != ib.name or ia.camera_id != ib.camera_id:
            diffs.append(f"image {iid}: {ia.name} (camera {ia.camera_id}) vs {ib.name} (camera {ib.camera_id})")
        if not np.array_equal(ia.cam_from_world().matrix(), ib.cam_from_world().matrix()):
            bad_pose += 1
        xa = np.array([p.xy for p in ia.points2D]).reshape(-1, 2)
        xb = np.array([p.xy for p in ib.points2D]).reshape(-1, 2)
        pa = np.array([p.point3D_id for p in ia.points2D], dtype=np.int64)
        pb = np.array([p.point3D_id for p in ib.points2D], dtype=np.int64)
        if not (np.array_equal(xa, xb) and np.array_equal(pa, pb)):
            bad_kp += 1
    if bad_pose:
        diffs.append(f"{bad_pose} image poses differ")
    if bad_kp:
        diffs.append(f"{bad_kp} images differ in keypoints or their point3D ids")
    if set(ra.points3D) != set(rb.points3D):
        diffs.append(f"{len(ra.points3D)} vs {len(rb.points3D)} points3D (or other ids)")
    bad_xyz = bad_rgb = bad_track = 0
    for pid in set(ra.points3D) & set(rb.points3D):
        pa, pb = ra.points3D[pid], rb.points3D[pid]
        bad_xyz += not np.array_equal(pa.xyz, pb.xyz)
        bad_rgb += not np.array_equal(pa.color, pb.color)
        ta = [(e.image_id, e.point2D_idx) for e in pa.track.elements]
        tb = [(e.image_id, e.point2D_idx) for e in pb.track.elements]
        bad_track += ta != tb
    for what, n in (("xyz", bad_xyz), ("colours", bad_rgb), ("tracks", bad_track)):
        if n:
            diffs.append(f"{n} points3D differ in {what}")
    return diffs


def summarize_model(path: Path) -> str:
    import pycolmap

    r = pycolmap.Reconstruction(str(path))
    return (f"{len(r.cameras)} cameras, {r.num_reg_images()} images, {r.num_points3D()} points3D, "
            f"{r.compute_num_observations()} observations, mean track {r.compute_mean_track_length():.4f}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("a", type=Path)
    ap.add_argument("b", type=Path)
    args = ap.parse_args(argv)
    ea, eb = _entries(args.a), _entries(args.b)
    ok = True
    for rel in sorted(set(ea) ^ set(eb)):
        print(f"only in {'A' if rel in ea else 'B'}: {rel}")
        ok = False
    differ = [rel for rel in sorted(set(ea) & set(eb)) if not _same_file(ea[rel], eb[rel])]
    models = sorted({str(Path(rel).parent) for rel in differ if rel.endswith(".bin")})
    for rel in differ:
        if not rel.endswith(".bin"):
            print(f"differs: {rel}")
            ok = False
    for m in models:
        diffs = compare_models(args.a / m, args.b / m)
        print(f"model {m}: files differ; " + ("same content" if not diffs else "; ".join(diffs)))
        ok &= not diffs
    same = len(set(ea) & set(eb)) - len(differ)
    print(f"{same} of {len(set(ea) | set(eb))} files identical")
    for m in ("sparse/0", "undistorted/sparse/0"):
        if (args.a / m).is_dir():
            print(f"A {m}: {summarize_model(args.a / m)}")
        if (args.b / m).is_dir():
            print(f"B {m}: {summarize_model(args.b / m)}")
    print("SAME" if ok else "DIFFERENT")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
