"""What a refactor must leave bit for bit: configs/test.py's metrics after 4 training steps and each
shipped model's transform on two fixed generated pairs (an object-sized and a scan-sized one).

    python experiments/fixed_outputs.py --out before.json      # on the old checkout
    python experiments/fixed_outputs.py --out after.json --compare before.json

--compare exits 1 and names what changed (steps_per_s, a timing, is left out).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import subprocess
import sys
import tempfile
import warnings

import numpy as np
from scipy.spatial.transform import Rotation

REPO = pathlib.Path(__file__).resolve().parents[1]


def training_metrics(steps: int = 4) -> list[dict]:
    with tempfile.TemporaryDirectory() as wd:
        subprocess.run([sys.executable, "-m", "psreg_jax.train", "--config=configs/test.py", f"--workdir={wd}",
                        f"--config.train.num_steps={steps}"], check=True, cwd=REPO, stdout=subprocess.DEVNULL)
        rows = [json.loads(line) for line in (pathlib.Path(wd) / "metrics.jsonl").read_text().splitlines()]
    return [{k: v for k, v in r.items() if k != "steps_per_s"} for r in rows]


def fixed_pairs():
    rng = np.random.default_rng(0)
    obj = rng.normal(size=(700, 3)) * np.array([0.5, 0.3, 0.2])
    scan = np.concatenate([rng.uniform(-1.5, 1.5, size=(4000, 3)) * np.array([1, 1, 0.02]),
                           rng.uniform(-1.5, 1.5, size=(2000, 3)) * np.array([0.02, 1, 1]) + np.array([1.5, 0, 1.5])])
    t = np.eye(4)
    t[:3, :3] = Rotation.from_euler("xyz", [10, 20, 30], degrees=True).as_matrix()
    t[:3, 3] = [0.1, -0.05, 0.02]
    out = {}
    for kind, cloud in (("object", obj), ("scan", scan)):
        keep = lambda: cloud[rng.permutation(len(cloud))[: int(0.8 * len(cloud))]]  # noqa: E731
        out[kind] = (keep() @ t[:3, :3].T + t[:3, 3], keep())
    return out


def shipped_transforms() -> dict[str, list]:
    import psreg_jax
    from psreg_jax.registration.shipped import SHIPPED_MODELS

    out = {}
    for name in SHIPPED_MODELS:
        if not SHIPPED_MODELS[name].path.is_file():  # 'demo': trained by make demo, not shipped
            continue
        for kind, (src, ref) in fixed_pairs().items():
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                out[f"{name}/{kind}"] = np.asarray(psreg_jax.register(src, ref, model=name).transform).tolist()
            print(name, kind, flush=True)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--compare", help="an earlier --out file: exit 1 if anything differs")
    args = ap.parse_args()
    result = {"training_metrics": training_metrics(), "shipped_transforms": shipped_transforms()}
    pathlib.Path(args.out).write_text(json.dumps(result, indent=1))
    if not args.compare:
        return 0
    before = json.loads(pathlib.Path(args.compare).read_text())
    changed = [k for k in ("training_metrics",) if before[k] != result[k]]
    changed += [k for k in sorted(set(before["shipped_transforms"]) | set(result["shipped_transforms"]))
                if before["shipped_transforms"].get(k) != result["shipped_transforms"].get(k)]
    print("identical" if not changed else f"changed: {', '.join(changed)}")
    return 1 if changed else 0


if __name__ == "__main__":
    sys.exit(main())
