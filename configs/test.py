"""Tiny PSReg used by the tests: narrow widths, small patches, CPU-fast."""

from .common import psreg_config


def get_config():
    c = psreg_config()
    c.name = "test"
    # three stages and one self/cross pair: the training step compiles in ~40 s here instead of ~180 s
    # (four stages, six blocks), and the tests compile it many times
    c.pyramid.num_stages = 3
    c.pyramid.neighbor_limits = (38, 36, 36)
    c.pyramid.patch_size = 32
    c.pyramid.bucket_multiple = (1024, 256, 128)  # one shape for all generated training pairs
    c.model.blocks = ("self", "cross")
    c.model.init_dim = 16
    c.model.group_norm = 8
    c.model.backbone_output_dim = 32
    c.model.transformer_hidden_dim = 32
    c.model.transformer_output_dim = 32
    c.model.num_correspondences = 64
    c.model.attention_block_rows = 32
    c.model.num_experts = 4
    c.prior.max_correspondences = 256
    c.prior.eval_source = "gt"
    c.prior.iterations = 2
    c.data.dataset = "synthetic"
    c.data.synthetic_pairs = 8
    c.data.synthetic_points = 800
    c.data.num_targets = 16
    c.data.max_gt_correspondences = 512
    c.train.num_steps = 6
    c.train.log_every = 1
    c.train.ckpt_every = 2
    c.optim.learning_rate = 1e-3
    return c
