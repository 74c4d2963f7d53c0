import nbformat as nbf

INSTALL = """# Install psreg-jax on Colab / a fresh machine (skipped when it is already importable):
# inside a checkout of the repository this installs that checkout.
import importlib.util, pathlib, subprocess, sys
if importlib.util.find_spec("psreg_jax") is None:
    root = next((p for p in [pathlib.Path.cwd(), *pathlib.Path.cwd().parents] if (p / "pyproject.toml").is_file()), None)
    if root is None:
        raise SystemExit("clone the psreg-jax repository and open this notebook from its notebooks/ folder")
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "-e", str(root)], check=True)"""


def nb(cells, path):
    n = nbf.v4.new_notebook()
    n.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    n.cells = [nbf.v4.new_markdown_cell(c[3:]) if c.startswith("md:") else nbf.v4.new_code_cell(c) for c in cells]
    nbf.write(n, path)


nb([
    "md:# psreg-jax quickstart\nFetch the packaged real data, register a held-out pair with the shipped object model (real CAD shapes in the unit sphere), look at the picture.",
    INSTALL,
    """from psreg_jax.data.fetch import fetch
paths = fetch(only="objects")   # CGAL + pybullet meshes from Debian/PyPI, sampled like ModelNet (cached)
paths""",
    """import numpy as np
from psreg_jax.data.packaged import packaged_objects
test = packaged_objects(paths["objects"], "test_cgal")   # held-out real-object meshes, ModelNet protocol
sample = test[29]   # the lion
print(sample["scene"], sample["src_points"].shape, sample["ref_points"].shape)""",
    """import psreg_jax
result = psreg_jax.register(sample["src_points"], sample["ref_points"])   # model="objects", the default
print(result.transform.round(3))
print("valid", result.valid, "inlier ratio", round(result.inlier_ratio, 3), "time", {k: round(v, 2) for k, v in result.timings.items()})""",
    """from psreg_jax.metrics import rotation_error_deg, translation_error
t_gt = sample["transform"]
print("RRE (deg):", rotation_error_deg(result.transform[:3, :3], t_gt[:3, :3]),
      " RTE:", translation_error(result.transform[:3, 3], t_gt[:3, 3]))""",
    """from psreg_jax.viz import plot_registration
from IPython.display import Image
plot_registration("quickstart.png", sample["ref_points"], sample["src_points"], result.transform,
                  (result.target_points, result.source_points), title=sample["scene"])
Image("quickstart.png")""",
    "md:The same from the command line: `psreg-register SRC.ply TGT.ply --plot result.png`.",
], "notebooks/quickstart.ipynb")

nb([
    "md:# Training a small model\nThe tiny test configuration on generated pairs, a few steps on CPU, then the evaluator. Swap in `configs/demo.py` (packaged objects) or `configs/3dmatch.py` with `data.root` for real runs.",
    INSTALL,
    """import json, pathlib, tempfile
import psreg_jax, importlib.resources
from psreg_jax.config import load_config_file
from psreg_jax.training import train_and_evaluate
config_path = pathlib.Path(psreg_jax.__file__).resolve().parents[1] / "configs" / "test.py"
c = load_config_file(config_path)
c.train.num_steps = 2
workdir = pathlib.Path(tempfile.mkdtemp()) / "run"
out = train_and_evaluate(c, workdir, progress=False)
[(r["step"], round(r["loss"], 3)) for r in out["history"]]""",
    """sorted(p.name for p in workdir.iterdir())   # checkpoints/, metrics.jsonl, tensorboard/, config.json""",
    """from psreg_jax.registration.api import Registrar
from psreg_jax.eval.report import markdown_table
from psreg_jax.eval.runner import run_evaluation
from psreg_jax.config import config_with
reg = Registrar.load(workdir)                   # the latest checkpoint; reg.config is the typed config
cfg = config_with("prior.eval_source='identity'", "prior.iterations=1", base=reg.config.surface())
res = run_evaluation(cfg, reg, workdir / "eval", splits=("val",), methods=("model", "icp"), max_pairs=1, progress=False)
print(markdown_table(res))""",
], "notebooks/train_small.ipynb")

nb([
    "md:# The jitted core inside your own JAX code\n`registration_fn(config)` is a pure function `(variables, PairBatch) -> RegistrationOutputs` of padded pytrees: use it under your own `jit`, `vmap` or `grad`. A `PairBatch` has a `pyramid`, an optional `prior` and optional training `targets`.",
    INSTALL,
    """import jax, jax.numpy as jnp, numpy as np
from psreg_jax.data.synthetic import fragment_pair
from psreg_jax.geometry import PyramidConfig, BucketRule, build_pair_pyramid, collate_pairs
from psreg_jax.model.geotransformer import ModelConfig
from psreg_jax.registration.inference import registration_fn, init_variables

pyramid = PyramidConfig(patch_size=32)                 # the geometry, shared by the pipeline and the model
config = ModelConfig(geometry=pyramid, init_dim=16, group_norm=8, backbone_output_dim=32, transformer_hidden_dim=32,
                     transformer_output_dim=32, num_correspondences=64)
pairs = [build_pair_pyramid(*fragment_pair(1200, seed=s)[:2], pyramid) for s in range(2)]
batch = collate_pairs(pairs, BucketRule(256))      # static padded shapes + validity masks, leading [B]
variables = init_variables(config, batch)         # or Registrar.load(...).variables for trained weights
fn = registration_fn(config)""",
    """@jax.jit
def my_pipeline(variables, batch):
    out = fn(variables, batch)                     # called inside the user's own jit
    r = out.transform[:, :3, :3]
    return jnp.einsum("bij,bij->b", r, r), out.valid

my_pipeline(variables, batch)""",
    """# padding never changes a result: the same pair in a larger bucket gives the same transform
big = collate_pairs(pairs[:1], BucketRule(512))
a, b = fn(variables, collate_pairs(pairs[:1], BucketRule(256))).transform, fn(variables, big).transform
float(jnp.abs(a - b).max())""",
], "notebooks/jax_integration.ipynb")
