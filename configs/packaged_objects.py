"""PSReg on the packaged objects under the ModelNet protocol: pybullet blobs 000-799 train,
800-899 val, 900-999 test, CGAL meshes a second test set.
Fetch first: psreg-fetch --only objects (data.root "" = the fetch cache)."""

from .common import modelnet_config


def get_config():
    c = modelnet_config()
    c.name = "psreg_packaged_objects"
    c.data.dataset = "packaged_objects"
    c.data.eval_splits = ("test", "test_cgal")
    c.train.num_steps = 100000
    c.optim.warmup_steps = 2000
    return c
