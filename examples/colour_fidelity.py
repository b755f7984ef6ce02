"""Do the exported colours reproduce the photos? (issue 33, photometric anchoring)

    python examples/colour_fidelity.py OUT [--image NAME]

Reads a finished run folder with pycolmap and plyfile only (as a trainer would) and prints
two comparisons, each as mean RGB (0..255) of the exported colours against the photos:

* ``points3D``: each point's colour against the mean of the pixels it is observed at in
  ``OUT/images`` (nearest pixel), averaged over the points; and how many points are black;
* ``gaussians``: the DC colour (0.5 + C0 * f_dc) of the opaque Gaussians (opacity > 0.5)
  whose centre projects into one image (the first by name, or ``--image``) against the pixel
  it lands on (occlusion is ignored: a fair average over a convex room, not per pixel);
* ``rendered``: ``gaussians.ply`` rendered (this package's CPU rasterizer, black background)
  into that image with its camera, against the photo, over the pixels the Gaussians cover
  (alpha >= 0.5 and >= 0.95): what a viewer of the PLY shows (``ratio``), and the rendered
  colour divided by alpha, the Gaussians' own colour without the black behind partly covered
  pixels (``ratio_over_alpha``).

A ratio near 1 means the colours match the photos' brightness. Gaussians that are not fully
opaque blend: their DC colours lie above the rendered colour they make together, so the
``gaussians`` ratio reads above the ``rendered`` one.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

SH_C0 = 0.28209479177387814  # the degree-0 SH basis constant (3DGS: RGB = 0.5 + C0 * f_dc)


def _read_rgb(path: Path) -> np.ndarray:
    from PIL import Image

    with Image.open(path) as im:  # the stored pixels, as COLMAP and trainers read them
        return np.asarray(im.convert("RGB"), dtype=np.float64)


def _pixel(img: np.ndarray, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Colours [M, 3] at COLMAP pixel coordinates xy [N, 2] (centre of the top-left pixel at
    0.5) and the [N] mask of those inside the image."""
    ij = np.floor(xy).astype(np.int64)
    ok = (ij[:, 0] >= 0) & (ij[:, 1] >= 0) & (ij[:, 0] < img.shape[1]) & (ij[:, 1] < img.shape[0])
    return img[ij[ok, 1], ij[ok, 0]], ok


def points_fidelity(out: Path) -> dict:
    """Mean point colour and mean observed pixel colour over the points3D of ``OUT/sparse/0``."""
    import pycolmap

    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    images = {}
    cols, obs = [], []
    for p in rec.points3D.values():
        seen = []
        for el in p.track.elements:
            im = rec.images[el.image_id]
            if im.name not in images:
                images[im.name] = _read_rgb(out / "images" / im.name)
            c, ok = _pixel(images[im.name], np.asarray(im.points2D[el.point2D_idx].xy)[None])
            if ok[0]:
                seen.append(c[0])
        if seen:
            cols.append(np.asarray(p.color, np.float64))
            obs.append(np.mean(seen, 0))
    cols, obs = np.asarray(cols), np.asarray(obs)
    return {"num_points": len(cols), "colour": cols.mean(0).round(1).tolist(),
            "observed": obs.mean(0).round(1).tolist(),
            "ratio": (cols.mean(0) / np.maximum(obs.mean(0), 1e-9)).round(3).tolist(),
            "black": int((cols.max(1) == 0).sum()),
            "mean_abs_diff": float(np.abs(cols - obs).mean().round(2))}


def gaussians_fidelity(out: Path, image_name: str | None = None) -> dict:
    """Mean DC colour of the opaque Gaussians seen in one image against the pixels they land on."""
    import pycolmap
    from plyfile import PlyData

    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    ims = sorted(rec.images.values(), key=lambda im: im.name)
    im = next(i for i in ims if i.name == image_name) if image_name else ims[0]
    v = PlyData.read(str(out / "gaussians.ply"))["vertex"].data
    xyz = np.stack([v["x"], v["y"], v["z"]], 1).astype(np.float64)
    rgb = np.clip(0.5 + SH_C0 * np.stack([v["f_dc_0"], v["f_dc_1"], v["f_dc_2"]], 1), 0, 1) * 255
    opaque = 1 / (1 + np.exp(-np.asarray(v["opacity"], np.float64))) > 0.5
    T = im.cam_from_world().matrix()
    xc = xyz @ T[:, :3].T + T[:, 3]
    front = opaque & (xc[:, 2] > 1e-6)
    xy = rec.cameras[im.camera_id].img_from_cam(xc[front])
    pix, ok = _pixel(_read_rgb(out / "images" / im.name), np.asarray(xy))
    col = rgb[front][ok]
    return {"image": im.name, "num_gaussians": int(ok.sum()), "colour": col.mean(0).round(1).tolist(),
            "observed": pix.mean(0).round(1).tolist(),
            "ratio": (col.mean(0) / np.maximum(pix.mean(0), 1e-9)).round(3).tolist()}


def rendered_fidelity(out: Path, image_name: str | None = None) -> dict:
    """Mean rendered colour of ``gaussians.ply`` in one image against the photo, on covered pixels."""
    import pycolmap
    import torch

    from colmap_vggtgs.exporters.colmap_model import colmap_camera_to_ours
    from colmap_vggtgs.exporters.ply import read_gaussians_ply
    from colmap_vggtgs.render import render

    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    ims = sorted(rec.images.values(), key=lambda im: im.name)
    im = next(i for i in ims if i.name == image_name) if image_name else ims[0]
    cam = colmap_camera_to_ours(rec.cameras[im.camera_id])
    g = read_gaussians_ply(out / "gaussians.ply")
    T = np.eye(4)
    T[:3] = im.cam_from_world().matrix()
    calib = torch.tensor([cam.fx, cam.fy, cam.cx, cam.cy, cam.k1, cam.k2, cam.k3, cam.p1, cam.p2],
                         dtype=torch.float32)
    with torch.no_grad():
        r = render(g, torch.as_tensor(T, dtype=torch.float32)[None], calib, cam.width, cam.height,
                   sh_degree=int(round(np.sqrt(g.sh_rest.shape[1] + 1))) - 1)
    rgb, alpha = r.rgb[0].numpy() * 255, r.alpha[0].numpy()
    photo = _read_rgb(out / "images" / im.name)
    res = {"image": im.name}
    for lo in (0.5, 0.95):
        m = alpha >= lo
        own = (rgb[m] / alpha[m][:, None]).mean(0)  # the Gaussians' colour, without the black behind them
        res[f"alpha>={lo}"] = {"pixels": int(m.sum()), "colour": rgb[m].mean(0).round(1).tolist(),
                               "observed": photo[m].mean(0).round(1).tolist(),
                               "ratio": (rgb[m].mean(0) / np.maximum(photo[m].mean(0), 1e-9)).round(3).tolist(),
                               "ratio_over_alpha": (own / np.maximum(photo[m].mean(0), 1e-9)).round(3).tolist()}
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", type=Path, help="a finished run folder")
    ap.add_argument("--image", help="the image the Gaussians are compared in (default: the first by name)")
    args = ap.parse_args()
    print(json.dumps({"points3D": points_fidelity(args.out),
                      "gaussians": gaussians_fidelity(args.out, args.image),
                      "rendered": rendered_fidelity(args.out, args.image)}, indent=1))


if __name__ == "__main__":
    main()
