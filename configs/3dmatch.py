"""PSReg on 3DMatch (full model; = ablation (d), PSMoE with ordered coding), and the paper's
ablation rows as variants: `--config=configs/3dmatch.py:VARIANT` (the old file names such as
configs/peal_3dmatch.py still load them).

    peal          (a) PEAL-3D, "w/o SMoE": prior anchors + one-way attention, dense FFNs
    vanilla_smoe  (b) a vanilla Switch MoE (the router sees the tokens only, no prior embedding)
    bc            (c) PSMoE with binary coding (matched 0 / unmatched 1)
    oc            (d) PSMoE with ordered coding (the full model, without this file's bucket ladder)
    tau01, tau03  the prior overlap threshold tau_o = 0.1 / 0.3 (0 is the default)

Bucket ladder (the full model): six padded shapes fitted (psreg-fit-buckets) to a
3DMatch-like spread of fragment sizes, 15k-30k points at 2.5 cm (experiments/bench_train.py
--epoch-shapes: 6 shapes, 8 % padding); fragments beyond it fall back to a x1.25 ladder per stage.
On your copy of 3DMatch, refit it: psreg-fit-buckets --config configs/3dmatch.py
--config.data.root=/data/3DMatch, and paste the printed line here.

Priors as in the paper: training pairs carry the first model's estimate (PEAL's safeguard replaces
one with fewer than 50 point matches by the ground truth). Dump them once, then train:
  python -m psreg_jax.train --config configs/geotransformer_3dmatch.py --workdir runs/geotr  (or
    psreg-export --geotransformer geotransformer-3dmatch.pth.tar --out geotr.psreg)
  psreg-dump-priors --config configs/3dmatch.py --config.data.root=/data/3DMatch
    --checkpoint runs/geotr --split train,val,3DMatch,3DLoMatch --out /data/3DMatch/priors_geotr
  python -m psreg_jax.train --config configs/3dmatch.py --config.data.root=/data/3DMatch
    --config.prior.file_root=/data/3DMatch/priors_geotr --workdir runs/psreg
"""

from .common import psreg_config

# variant -> (config name, changes to the PSReg config)
VARIANTS = {
    "peal": ("peal_3dmatch", {("model", "moe"): "none"}),
    "vanilla_smoe": ("psreg_vanilla_smoe", {("model", "moe"): "vanilla"}),
    "bc": ("psreg_bc", {("model", "coding"): "binary"}),
    "oc": ("psreg_oc", {}),
    "tau01": ("psreg_tau01", {("prior", "tau_o"): 0.1}),
    "tau03": ("psreg_tau03", {("prior", "tau_o"): 0.3}),
}


def get_config(variant=None):
    c = psreg_config()
    c.prior.train_source = "file"  # the first model's priors (above)
    if variant is None:
        c.pyramid.bucket_shapes = ((17136, 4544, 1136, 304), (20384, 5440, 1392, 352), (24688, 6608, 1696, 448),
                                   (26896, 7104, 1808, 480), (30992, 8240, 2064, 560), (31536, 8496, 2224, 608))
        c.pyramid.bucket_growth = 1.25
        return c
    c.name, changes = VARIANTS[variant]
    for (section, key), value in changes.items():
        c[section][key] = value
    return c
