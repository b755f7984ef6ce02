"""Write a synthetic image sequence with exact ground truth, for the quick start.

    python examples/make_synthetic_sequence.py demo/ --frames 40 --size 320x240
    colmap-vggtgs reconstruct demo/images demo/out --device cpu
    colmap-vggtgs evaluate demo/out --gt demo/images/groundtruth.txt --gt-calib demo/images/calibration.json

The images are rendered exactly through an OPENCV camera with visible barrel
distortion (k1 = -0.25), so the calibration error of a run can be measured.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from colmap_vggtgs.synthetic import make_sequence


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("out", type=Path, help="folder to create; images go to OUT/images")
    p.add_argument("--frames", type=int, default=40)
    p.add_argument("--size", default="320x240", help="WIDTHxHEIGHT")
    p.add_argument("--trajectory", default="orbit", choices=["orbit", "loop", "line", "rotation"])
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    w, h = (int(v) for v in args.size.lower().split("x"))
    seq = make_sequence(num_frames=args.frames, width=w, height=h, trajectory=args.trajectory, seed=args.seed)
    folder = seq.write(args.out / "images")
    print(f"wrote {len(seq.names)} frames, groundtruth.txt and calibration.json to {folder}")


if __name__ == "__main__":
    main()
