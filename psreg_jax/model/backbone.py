"""KPConv-FPN backbone (GeoTransformer's 3DMatch / ModelNet layouts), on a padded pair.

Input: one padded pair (the arrays of `psreg_jax.geometry.pad_pair`, cloud axis [2]).
Output: coarse features at the last stage [2, N_c, 2**S * init_dim] and fine features at
`fine_stage` [2, N_f, output_dim].
"""

from __future__ import annotations

import flax.linen as nn
import jax.numpy as jnp

from psreg_jax.model.kpconv import ConvBlock, LastUnaryBlock, ResidualBlock, UnaryBlock, nearest_upsample


class KPConvFPN(nn.Module):
    num_stages: int = 4
    init_dim: int = 64
    output_dim: int = 256
    kernel_size: int = 15
    init_radius: float = 0.0625
    init_sigma: float = 0.05
    group_norm: int = 32
    fine_stage: int = 1

    @nn.compact
    def __call__(self, batch):
        pts, masks = batch["points"], batch["masks"]
        r = [self.init_radius * 2**s for s in range(self.num_stages)]
        sg = [self.init_sigma * 2**s for s in range(self.num_stages)]
        gn = self.group_norm
        x = masks[0][..., None].astype(jnp.float32)  # input feature: ones on real points
        x = ConvBlock(self.init_dim, r[0], sg[0], gn, name="encoder1_1")(
            pts[0], pts[0], x, batch["neighbors"][0], masks[0]
        )
        self.sow("intermediates", "out:encoder1_1", x)
        x = ResidualBlock(2 * self.init_dim, r[0], sg[0], gn, name="encoder1_2")(
            pts[0], pts[0], x, batch["neighbors"][0], masks[0], masks[0]
        )
        self.sow("intermediates", "out:encoder1_2", x)
        feats = [x]
        for s in range(1, self.num_stages):
            c = self.init_dim * 2**s
            x = ResidualBlock(c, r[s - 1], sg[s - 1], gn, strided=True, name=f"encoder{s + 1}_1")(
                pts[s], pts[s - 1], x, batch["subsampling"][s - 1], masks[s], masks[s - 1]
            )
            self.sow("intermediates", f"out:encoder{s + 1}_1", x)
            for j in (2, 3):
                x = ResidualBlock(2 * c, r[s], sg[s], gn, name=f"encoder{s + 1}_{j}")(
                    pts[s], pts[s], x, batch["neighbors"][s], masks[s], masks[s]
                )
                self.sow("intermediates", f"out:encoder{s + 1}_{j}", x)
            feats.append(x)

        latent = feats[-1]
        for s in range(self.num_stages - 2, self.fine_stage - 1, -1):
            latent = jnp.concatenate(
                [nearest_upsample(latent, batch["upsampling"][s]), feats[s]], axis=-1
            )
            if s > self.fine_stage:
                latent = UnaryBlock(feats[s].shape[-1], gn, name=f"decoder{s + 1}")(latent, masks[s])
            else:
                latent = LastUnaryBlock(self.output_dim, name=f"decoder{s + 1}")(latent, masks[s])
            self.sow("intermediates", f"out:decoder{s + 1}", latent)
        return feats[-1], latent
