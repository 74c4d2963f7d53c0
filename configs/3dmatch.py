"""PSReg on 3DMatch (full model; = ablation (d), PSMoE with ordered coding).

Bucket ladder: six padded shapes fitted (python -m psreg_jax.geometry.buckets) to a 3DMatch-like
spread of fragment sizes, 15k-30k points at 2.5 cm (experiments/bench_train.py --epoch-shapes:
6 shapes, 8 % padding); fragments beyond it fall back to a x1.25 ladder per stage. On your copy of
3DMatch, refit it: python -m psreg_jax.geometry.buckets --config configs/3dmatch.py
--config.data.root=/data/3DMatch, and paste the printed line here.

Priors as in the paper: training pairs carry the first model's estimate (PEAL's safeguard replaces
one with fewer than 50 point matches by the ground truth). Dump them once, then train:
  python -m psreg_jax.train --config configs/geotransformer_3dmatch.py --workdir runs/geotr  (or
    python -m psreg_jax.export --geotransformer geotransformer-3dmatch.pth.tar --out geotr.psreg)
  python -m psreg_jax.priors.dump --config configs/3dmatch.py --config.data.root=/data/3DMatch
    --checkpoint runs/geotr --split train,val,3DMatch,3DLoMatch --out /data/3DMatch/priors_geotr
  python -m psreg_jax.train --config configs/3dmatch.py --config.data.root=/data/3DMatch
    --config.prior.file_root=/data/3DMatch/priors_geotr --workdir runs/psreg
"""

from psreg_jax.config import psreg_config


def get_config():
    c = psreg_config()
    c.pyramid.bucket_shapes = ((17136, 4544, 1136, 304), (20384, 5440, 1392, 352), (24688, 6608, 1696, 448),
                               (26896, 7104, 1808, 480), (30992, 8240, 2064, 560), (31536, 8496, 2224, 608))
    c.pyramid.bucket_growth = 1.25
    c.prior.train_source = "file"
    return c
