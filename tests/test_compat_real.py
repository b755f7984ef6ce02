"""Compatibility on a real run (issue 33): what COLMAP, the original 3DGS, gsplat and viewers
read in a run folder, checked through their file formats and public APIs, not copies of their
code. One small run of TUM fr3 office (17 frames at 160 px, short budgets), shared by the tests;
skipped without ``../shared/data``.

* pycolmap loads ``sparse/0`` with every frame, the images are what the cameras say, and its
  bundle adjuster runs on the model (how the points3D are made is not assumed);
* ``undistorted/`` is what the 3DGS reader opens: PINHOLE cameras, ``images/<basename>`` of the
  camera's size, unique keys up to the first dot, points3D to initialise from;
* gsplat's example ``Parser`` reads both folders (only when ``datasets.colmap`` from gsplat's
  examples is importable);
* ``gaussians.ply`` has the 3DGS layout at SH degree 3 and the properties gsplat's exporter writes;
* the map's colours are the photos' (photometric anchoring).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from colmap_vggtgs.exporters.ply import gaussian_ply_attributes

SEQUENCE = "tum_fr3_office_17"
QUICK = ["--max-size", "160", "--set", "ba.iterations=30", "--set", "tracking.iterations=10", "--device", "cpu", "-q"]


@pytest.fixture(scope="module")
def real_run(tmp_path_factory):
    from conftest import SHARED_DATA

    data = SHARED_DATA / SEQUENCE
    if not data.is_dir():
        pytest.skip(f"real test data not found at {data}")
    out = tmp_path_factory.mktemp("real") / "out"
    r = subprocess.run([sys.executable, "-m", "colmap_vggtgs.cli.main", "reconstruct", str(data), str(out), *QUICK],
                       capture_output=True, text=True, timeout=1200)
    assert r.returncode == 0, r.stderr[-3000:]
    return data, out


def _stored_size(path: Path) -> tuple[int, int]:
    from PIL import Image

    with Image.open(path) as im:
        return im.size


def test_pycolmap_loads_the_model_and_its_bundle_adjuster_runs(real_run, tmp_path):
    import pycolmap

    data, out = real_run
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    n_frames = len([ln for ln in (data / "rgb.txt").read_text().splitlines() if ln.strip() and ln[0] != "#"])
    assert rec.num_reg_images() == rec.num_images() == n_frames and rec.num_points3D() > 0
    for im in rec.images.values():
        cam = rec.cameras[im.camera_id]
        assert cam.model.name in ("OPENCV", "FULL_OPENCV")
        assert _stored_size(out / "images" / im.name) == (cam.width, cam.height)
    files = sorted(p.relative_to(out / "images").as_posix() for p in (out / "images").rglob("*") if p.is_file())
    assert files == sorted(im.name for im in rec.images.values())  # gsplat pairs sorted files with sorted names
    before = rec.compute_mean_reprojection_error()
    opts = pycolmap.BundleAdjustmentOptions()
    opts.refine_focal_length = opts.refine_extra_params = opts.refine_principal_point = False
    pycolmap.bundle_adjustment(rec, opts)
    after = rec.compute_mean_reprojection_error()
    # the model is a robust (soft-L1) adjustment's optimum: COLMAP's squared-loss adjuster moves
    # its mean error a little either way, never far (measured 0.483 -> 0.492 px on fr3 office)
    assert np.isfinite(after) and abs(after - before) <= 0.05 * before, (before, after)
    rec.write(str(tmp_path))  # and it writes back
    assert pycolmap.Reconstruction(str(tmp_path)).num_reg_images() == n_frames


def test_the_undistorted_folder_is_what_the_3dgs_reader_opens(real_run):
    import pycolmap
    from PIL import Image

    _, out = real_run
    und = out / "undistorted"
    rec = pycolmap.Reconstruction(str(und / "sparse" / "0"))  # 3DGS reads cameras/images/points3D .bin
    keys = set()
    for im in rec.images.values():
        cam = rec.cameras[im.camera_id]
        assert cam.model.name in ("PINHOLE", "SIMPLE_PINHOLE")
        path = und / "images" / os.path.basename(im.name)  # the reader drops any folder of the name
        with Image.open(path) as f:
            assert f.size == (cam.width, cam.height)
        keys.add(os.path.basename(im.name).split(".")[0])
    assert len(keys) == rec.num_images()  # its per-image keys (exposure, renders) do not collide
    assert rec.num_points3D() > 0  # it initialises the Gaussians from them
    assert (und / "image_names.json").is_file()  # TUM names are renamed: say from what


def test_gsplat_parser_reads_both_folders(real_run):
    colmap = pytest.importorskip("datasets.colmap", reason="gsplat's examples (datasets/colmap.py) not on the path")
    _, out = real_run
    for folder in (out, out / "undistorted"):
        parser = colmap.Parser(data_dir=str(folder), factor=1, normalize=False, test_every=8)
        assert len(parser.image_names) > 0 and len(parser.points) > 0


def test_gaussians_ply_has_the_3dgs_layout_at_degree_3(real_run):
    from plyfile import PlyData

    _, out = real_run
    ply = PlyData.read(str(out / "gaussians.ply"))
    assert not ply.text and ply.byte_order == "<" and ply.elements[0].name == "vertex"
    v = ply["vertex"].data
    assert list(v.dtype.names) == gaussian_ply_attributes(15)  # what 3DGS's save_ply writes at degree 3
    assert all(v.dtype[k] == np.dtype("<f4") for k in v.dtype.names)
    rest = [k for k in v.dtype.names if k.startswith("f_rest_")]
    assert len(rest) == 3 * (3 + 1) ** 2 - 3  # GaussianModel.load_ply's assertion at max_sh_degree 3
    data = np.stack([v[k] for k in v.dtype.names], 1)
    assert np.isfinite(data).all() and len(v) > 0


def test_the_map_reproduces_the_photos_brightness(real_run):
    """Opaque Gaussians seen in the first image against the pixels they land on (their mean
    colour; occlusion ignored), and the PLY rendered into that image on the pixels it covers."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
    from colour_fidelity import gaussians_fidelity, rendered_fidelity

    _, out = real_run
    g = gaussians_fidelity(out)
    assert g["num_gaussians"] > 100
    assert all(0.8 < r < 1.25 for r in g["ratio"]), g  # unanchored: 0.43-0.49 (issue 33)
    r = rendered_fidelity(out)["alpha>=0.5"]  # the colour of what covers the pixel (short budgets: partial cover)
    assert all(0.8 < x < 1.25 for x in r["ratio_over_alpha"]), r
