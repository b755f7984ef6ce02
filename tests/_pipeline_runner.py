"""Subprocess entry for tests/test_pipeline.py: one synthetic run with a ground-truth prior.

    python tests/_pipeline_runner.py IMAGES OUT [--resume]

The sequence is regenerated deterministically (same arguments as the test), so the
frontend can read its ground truth; everything else is the real pipeline.
"""

import sys
from pathlib import Path

from colmap_vggtgs.config import Settings
from colmap_vggtgs.frontend.synthetic import GroundTruthFrontend, PriorPerturbation
from colmap_vggtgs.pipeline import reconstruct
from colmap_vggtgs.synthetic import make_sequence

SEQUENCE = dict(num_frames=24, width=96, height=72, trajectory="orbit", seed=3)
PERTURB = PriorPerturbation(focal_scale=1.05, pp_offset_frac=0.02, rot_noise_deg=1.0, trans_noise=0.01,
                            depth_scale_err=0.03, depth_noise=0.02, seed=1)
OVERRIDES = {
    "device": "cpu", "seed": 0,
    "windows": {"size": 3},
    "ba": {"iterations": 30, "init_stride": 4, "densify_from": 10, "densify_until": 20, "densify_every": 10},
    "tracking": {"iterations": 10, "batch_size": 8},
    "loops": {"enabled": False},
    "export": {"undistorted": False, "max_points": 2000},
}


def settings() -> Settings:
    return Settings().merged(OVERRIDES)


def main() -> None:
    images, out = Path(sys.argv[1]), Path(sys.argv[2])
    seq = make_sequence(**SEQUENCE)
    reconstruct(images, out, settings(), resume="--resume" in sys.argv, progress=False,
                frontend=GroundTruthFrontend(seq, PERTURB))


if __name__ == "__main__":
    main()
