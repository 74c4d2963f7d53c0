"""The scan model in any pose: every 4th packaged 3DMatch-like test pair, registered in its own pose
and turned about the source's centroid by two random rotations (seeded), success = RRE < 15 deg
and RTE < 0.3 m (the object tables' criterion).

    python experiments/scans_any_pose.py [--model scans] [--json]
"""

from __future__ import annotations

import argparse
import json

import numpy as np
from scipy.spatial.transform import Rotation

import psreg_jax
from psreg_jax.data.fetch import fetch
from psreg_jax.data.threedmatch import ThreeDMatchPairs
from psreg_jax.metrics import rotation_error_deg


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="scans")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    ds = ThreeDMatchPairs(fetch(only="scans")["scans"], "3DMatch", point_limit=None, train=False)
    rows = []
    for idx in range(0, len(ds), 4):
        s = ds[idx]
        ref, src, t = s["ref_points"], s["src_points"], s["transform"]
        c = src.mean(0)
        for k in range(3):
            turn = np.eye(3) if k == 0 else Rotation.random(random_state=100 * idx + k).as_matrix()
            r = psreg_jax.register((src - c) @ turn.T + c, ref, model=args.model)
            est = r.transform.copy()  # the estimate for the unturned source
            est[:3, 3] += est[:3, :3] @ (c - turn @ c)
            est[:3, :3] = est[:3, :3] @ turn
            rre = rotation_error_deg(est[:3, :3], t[:3, :3])
            rte = float(np.linalg.norm(est[:3, 3] - t[:3, 3]))
            rows.append({"pair": idx, "pose": "own" if k == 0 else f"turned {k}", "rre": rre, "rte": rte,
                         "ok": bool(rre < 15 and rte < 0.3), "valid": bool(r.valid)})
    own = [r for r in rows if r["pose"] == "own"]
    turned = [r for r in rows if r["pose"] != "own"]
    summary = {"model": args.model, "pairs": len(own),
               "own_pose_success": sum(r["ok"] for r in own), "turned": len(turned),
               "turned_success": sum(r["ok"] for r in turned),
               "own_pose_rre_median": round(float(np.median([r["rre"] for r in own])), 2),
               "turned_rre_median": round(float(np.median([r["rre"] for r in turned])), 2)}
    print(json.dumps(rows + [summary]) if args.json else json.dumps(summary))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
