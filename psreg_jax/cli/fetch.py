"""psreg-fetch [--only PART] [--cache-dir DIR]: fetch the packaged real data
and build its datasets (psreg_jax/data/fetch.py says what each part is)."""

from __future__ import annotations

import argparse
import sys

from psreg_jax.data.fetch import PARTS, FetchError, fetch
from psreg_jax.data.fetch import __doc__ as FETCH_DOC
from psreg_jax.runtime.cache_dir import default_cache_dir


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="psreg-fetch", description=FETCH_DOC,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cache-dir", default=None, help=f"where to keep everything (default {default_cache_dir()}, "
                                                      "or $PSREG_CACHE)")
    ap.add_argument("--only", choices=PARTS, default=None,
                    help="fetch one part only (rooms is only built when asked for: ~30 min)")
    args = ap.parse_args(argv)
    try:
        paths = fetch(args.cache_dir, args.only)
    except FetchError as e:
        print(f"fetch: {e}", file=sys.stderr)
        return 2
    except FileNotFoundError as e:
        print(f"fetch: {e}", file=sys.stderr)
        return 2
    for k, v in paths.items():
        stamp = v / ("furniture_build.json" if k == "furniture" else "build.json")
        print(f"{k}: {v}  ({stamp.read_text().strip()})".replace("\n", " "))
    return 0



if __name__ == "__main__":
    from psreg_jax.cli import run_script

    run_script(main)
