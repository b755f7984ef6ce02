"""What trainers read: ``OUT/images`` holds the pixels the model describes, and ``OUT/undistorted``
is what the original 3DGS reader opens as it is (issue 33).

* EXIF-rotated JPEGs are written upright (COLMAP, its undistorter and trainers ignore the tag);
  frames of another size (``allow_mixed_sizes``) are written at the input size;
* a stored size that disagrees with its camera is an ExportError, never COLMAP's abort;
* undistorted names are flat and unique up to their first dot (the 3DGS reader opens
  ``images/<basename>`` and keys images by the basename up to its first dot), with the mapping
  in ``undistorted/image_names.json``.

The models here are built with pycolmap's public API (cameras and posed images, no points),
so the tests do not depend on how the exporter makes its points3D.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from colmap_vggtgs.config import InputSettings
from colmap_vggtgs.errors import ExportError
from colmap_vggtgs.exporters.images import link_images
from colmap_vggtgs.exporters.undistort import trainer_key, trainer_names, write_undistorted
from colmap_vggtgs.io import read_frames


def _textured(w, h, seed):
    rng = np.random.default_rng(seed)
    small = (rng.random((h // 8 + 1, w // 8 + 1, 3)) * 255).astype(np.uint8)
    return np.kron(small, np.ones((8, 8, 1), np.uint8))[:h, :w]  # blocks: JPEG keeps them


def _save(path: Path, rgb: np.ndarray, orientation: int = 1) -> None:
    from PIL import Image

    path.parent.mkdir(parents=True, exist_ok=True)
    im = Image.fromarray(rgb)
    if orientation != 1:
        exif = Image.Exif()
        exif[0x0112] = orientation
        im.save(path, quality=95, exif=exif)
    else:
        im.save(path, quality=95)


def _model(out: Path, names, size, model="OPENCV"):
    """``OUT/sparse/0``: one camera of ``size`` (W, H) and every name posed along x."""
    import pycolmap

    W, H = size
    params = [0.9 * W, 0.9 * W, W / 2, H / 2] + ([0.02, -0.01, 0.0, 0.0] if model == "OPENCV" else [])
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(model=model, width=W, height=H, params=params, camera_id=1))
    for i, n in enumerate(names):
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(np.eye(3)), np.array([-0.1 * i, 0.0, 0.0]))
        rec.add_image_with_trivial_frame(pycolmap.Image(name=n, camera_id=1, image_id=i + 1), pose)
    (out / "sparse" / "0").mkdir(parents=True, exist_ok=True)
    rec.write(str(out / "sparse" / "0"))
    return rec


def _stored(path: Path):
    from PIL import Image

    with Image.open(path) as im:
        return im.size, int(im.getexif().get(0x0112, 1) or 1), np.asarray(im.convert("RGB"))


@pytest.mark.parametrize("copy", [False, True])
def test_exif_rotated_jpegs_are_written_upright(tmp_path, copy):
    upright = [_textured(96, 72, i) for i in range(3)]
    for i, rgb in enumerate(upright):  # stored 72x96, displayed 96x72 (orientation 6: rotate 90 cw to view)
        _save(tmp_path / "in" / f"{i}.jpg", np.ascontiguousarray(np.rot90(rgb, 1)), orientation=6)
    source = read_frames(tmp_path / "in", InputSettings(max_size=0))
    assert source.original_size == (96, 72)
    out = tmp_path / "out"
    link_images(out, source.frames, copy=copy, load_image=source.load_original)
    for i, rgb in enumerate(upright):
        p = out / "images" / f"{i}.jpg"
        assert not p.is_symlink()
        size, orientation, pixels = _stored(p)
        assert size == (96, 72) and orientation == 1
        err = np.abs(pixels.astype(int) - rgb).mean()  # the upright pixels, through two JPEG encodings
        assert err < 15 and err < 0.3 * np.abs(pixels.astype(int) - rgb[::-1, ::-1]).mean()
    _model(out, [f.name for f in source.frames], source.original_size)
    und = write_undistorted(out)  # COLMAP read the raw rotated files and aborted here before
    assert len(list((und / "images").iterdir())) == 3


def test_frames_of_another_size_are_written_at_the_input_size(tmp_path):
    for i in range(3):
        _save(tmp_path / "in" / f"{i}.png", _textured(96, 72, i))
    _save(tmp_path / "in" / "3.png", _textured(120, 90, 3))
    source = read_frames(tmp_path / "in", InputSettings(max_size=0, allow_mixed_sizes=True))
    out = tmp_path / "out"
    link_images(out, source.frames, load_image=source.load_original)
    assert (out / "images" / "0.png").is_symlink() and not (out / "images" / "3.png").is_symlink()
    assert all(_stored(out / "images" / f"{i}.png")[0] == (96, 72) for i in range(4))
    _model(out, [f.name for f in source.frames], source.original_size)
    write_undistorted(out)


def test_an_image_that_disagrees_with_its_camera_is_an_error_not_an_abort(tmp_path):
    out = tmp_path / "out"
    for i in range(2):
        _save(out / "images" / f"{i}.png", _textured(96, 72, i))
    _save(out / "images" / "2.png", _textured(72, 96, 2))  # e.g. linked raw from an EXIF-rotated file
    _model(out, ["0.png", "1.png", "2.png"], (96, 72))
    with pytest.raises(ExportError, match="2.png: it is 72x96 but its camera is 96x72"):
        write_undistorted(out)
    assert sorted(p.name for p in out.iterdir()) == ["images", "sparse"]


def test_trainer_names_are_flat_and_unique_before_the_first_dot():
    tum = [f"rgb/1341847981.{k:06d}.jpg" for k in (726650, 730674, 738736)]
    names = trainer_names(tum)
    assert names["rgb/1341847981.726650.jpg"] == "rgb_1341847981_726650.jpg"
    keys = [trainer_key(n) for n in names.values()]
    assert len(set(keys)) == 3 and all("/" not in n for n in names.values())
    assert trainer_names(["a.png", "b.png"]) == {"a.png": "a.png", "b.png": "b.png"}  # already fine: kept
    clash = trainer_names(["x/a.b.png", "x_a_b.png", "x_a.b.png"])  # still colliding once flattened
    assert len({trainer_key(n) for n in clash.values()}) == 3
    assert trainer_names(["A.png", "a.png"])["A.png"] != "A.png"  # one file on a case-insensitive disk


def test_the_3dgs_reader_finds_every_undistorted_image(tmp_path):
    """What the original 3DGS ``readColmapCameras`` does with ``undistorted/``: PINHOLE cameras,
    ``images/<basename of the name>`` opened, images keyed by the basename up to the first dot;
    ``image_names.json`` maps the model's names to the renamed ones."""
    import pycolmap

    out = tmp_path / "out"
    names = [f"rgb/13418479{80 + i}.{k:06d}.jpg" for i, k in enumerate((722988, 726650, 730674, 738736))]
    names += ["rgb/1341847984.000001.jpg"]  # one key with the previous one's prefix
    for i, n in enumerate(names):
        _save(out / "images" / n, _textured(96, 72, i))
    _model(out, names, (96, 72))
    und = write_undistorted(out)
    rec = pycolmap.Reconstruction(str(und / "sparse" / "0"))
    keys = set()
    for im in rec.images.values():
        cam = rec.cameras[im.camera_id]
        assert cam.model.name in ("PINHOLE", "SIMPLE_PINHOLE")
        path = und / "images" / os.path.basename(im.name)
        assert path.is_file()
        assert _stored(path)[0] == (cam.width, cam.height)
        keys.add(os.path.basename(path).split(".")[0])
    assert len(keys) == len(names) == rec.num_images()
    mapping = json.loads((und / "image_names.json").read_text())["undistorted_from_model"]
    assert sorted(mapping) == sorted(names) and sorted(mapping.values()) == sorted(im.name for im in rec.images.values())
    # the poses follow the renames
    src = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    by_name = {im.name: im for im in rec.images.values()}
    for im in src.images.values():
        np.testing.assert_allclose(by_name[mapping[im.name]].cam_from_world().matrix(),
                                   im.cam_from_world().matrix(), atol=1e-12)


@pytest.mark.parametrize("fitted_degree", [0, 1, 3])
def test_gaussians_ply_carries_what_gsplat_exports_and_3dgs_loads(fitted_degree, tmp_path):
    """Our PLY against gsplat's own exporter (``gsplat.export_splats``, given the raw parameters
    as its trainer does: log scales, opacity logits, wxyz quaternions, SH): every property gsplat
    writes is there with the same values; the SH rest is degree 3 (what the original 3DGS
    ``load_ply`` asserts at its default), zeros above the fitted degree."""
    import torch
    from plyfile import PlyData

    from colmap_vggtgs.exporters.ply import write_gaussians_ply
    from colmap_vggtgs.types import Gaussians

    gsplat = pytest.importorskip("gsplat")
    n, K = 50, (fitted_degree + 1) ** 2 - 1
    gen = torch.Generator().manual_seed(0)
    q = torch.randn(n, 4, generator=gen)
    g = Gaussians(torch.randn(n, 3, generator=gen), q / q.norm(dim=1, keepdim=True), torch.randn(n, 3, generator=gen),
                  torch.randn(n, generator=gen), torch.randn(n, 3, generator=gen), torch.randn(n, K, 3, generator=gen))
    ours = PlyData.read(str(write_gaussians_ply(tmp_path / "ours.ply", g)))["vertex"].data
    rest = torch.zeros(n, 15, 3)
    rest[:, :K] = g.sh_rest
    gsplat.export_splats(g.means, g.log_scales, g.quats, g.opacity_logits, g.sh_dc[:, None], rest,
                         format="ply", save_to=str(tmp_path / "gsplat.ply"))
    theirs = PlyData.read(str(tmp_path / "gsplat.ply"))["vertex"].data
    assert set(theirs.dtype.names) <= set(ours.dtype.names)
    assert set(ours.dtype.names) - set(theirs.dtype.names) == {"nx", "ny", "nz"}  # 3DGS's zero normals
    for k in theirs.dtype.names:
        np.testing.assert_allclose(ours[k], theirs[k], rtol=1e-6, atol=1e-7, err_msg=k)
    assert len([k for k in ours.dtype.names if k.startswith("f_rest_")]) == 45
