"""KPConv-FPN backbone (GeoTransformer's 3DMatch / ModelNet layouts), on a padded pair.

Input: the `PyramidArrays` of one padded pair (cloud axis [2]).
Output: coarse features at the last stage [2, N_c, 2**S * init_dim] and fine features at
`fine_stage` [2, N_f, output_dim].
"""

from __future__ import annotations

import flax.linen as nn

from psreg_jax.batch import PyramidArrays
from psreg_jax.model.config import ModelConfig
from psreg_jax.model.kpconv import ConvBlock, DecoderBlock, ResidualBlock


class KPConvFPN(nn.Module):
    config: ModelConfig

    @nn.compact
    def __call__(self, pyramid: PyramidArrays):
        cfg = self.config
        pts, masks, nbrs = pyramid.points, pyramid.masks, pyramid.neighbors
        r = [cfg.init_radius * 2**s for s in range(cfg.num_stages)]
        sg = [cfg.kernel_sigma * 2**s for s in range(cfg.num_stages)]
        gn, ks, d0 = cfg.group_norm, cfg.kernel_size, cfg.init_dim
        impl = cfg.kernel_impl()
        x = masks[0][..., None].astype(cfg.dtype)  # input feature: ones on real points (sets the compute dtype)
        x = ConvBlock(d0, r[0], sg[0], gn, ks, impl, name="encoder1_1")(pts[0], pts[0], x, nbrs[0], masks[0])
        self.sow("intermediates", "out:encoder1_1", x)
        x = ResidualBlock(2 * d0, r[0], sg[0], gn, ks, impl=impl, name="encoder1_2")(pts[0], pts[0], x, nbrs[0], masks[0],
                                                                          masks[0])
        self.sow("intermediates", "out:encoder1_2", x)
        feats = [x]
        for s in range(1, cfg.num_stages):
            c = d0 * 2**s
            x = ResidualBlock(c, r[s - 1], sg[s - 1], gn, ks, strided=True, impl=impl, name=f"encoder{s + 1}_1")(
                pts[s], pts[s - 1], x, pyramid.subsampling[s - 1], masks[s], masks[s - 1]
            )
            self.sow("intermediates", f"out:encoder{s + 1}_1", x)
            for j in (2, 3):
                x = ResidualBlock(2 * c, r[s], sg[s], gn, ks, impl=impl, name=f"encoder{s + 1}_{j}")(
                    pts[s], pts[s], x, nbrs[s], masks[s], masks[s]
                )
                self.sow("intermediates", f"out:encoder{s + 1}_{j}", x)
            feats.append(x)

        latent = feats[-1]
        for s in range(cfg.num_stages - 2, cfg.fine_stage - 1, -1):
            last = s == cfg.fine_stage
            out_dim = cfg.backbone_output_dim if last else feats[s].shape[-1]
            latent = DecoderBlock(out_dim, gn, last=last, impl=impl, name=f"decoder{s + 1}")(
                latent, pyramid.upsampling[s], feats[s], masks[s])
            self.sow("intermediates", f"out:decoder{s + 1}", latent)
        return feats[-1], latent
