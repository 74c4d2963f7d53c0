"""PSReg on 3DMatch (full model; = ablation (d), PSMoE with ordered coding).

Bucket ladder: six padded shapes fitted (python -m psreg_jax.geometry.buckets) to a 3DMatch-like
spread of fragment sizes, 15k-30k points at 2.5 cm (experiments/bench_train.py --epoch-shapes:
6 shapes, 8 % padding); fragments beyond it fall back to a x1.25 ladder per stage. On your copy of
3DMatch, refit it: python -m psreg_jax.geometry.buckets --config configs/3dmatch.py
--config.data.root=/data/3DMatch, and paste the printed line here.
"""

from psreg_jax.config import psreg_config


def get_config():
    c = psreg_config()
    c.pyramid.bucket_shapes = ((17136, 4544, 1136, 304), (20384, 5440, 1392, 352), (24688, 6608, 1696, 448),
                               (26896, 7104, 1808, 480), (30992, 8240, 2064, 560), (31536, 8496, 2224, 608))
    c.pyramid.bucket_growth = 1.25
    return c
