"""PSReg on the packaged objects under the ModelNet protocol: pybullet blobs 000-799 train,
800-899 val, 900-999 test, CGAL meshes a second test set.
Fetch first: python -m psreg_jax.data.fetch --only objects (data.root "" = the fetch cache)."""

from psreg_jax.config import modelnet_config


def get_config():
    c = modelnet_config()
    c.name = "psreg_packaged_objects"
    c.data.dataset = "packaged_objects"
    c.data.eval_splits = ("test", "test_cgal")
    c.train.num_steps = 100000
    c.optim.warmup_steps = 2000
    return c
