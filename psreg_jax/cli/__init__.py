"""What every entry point shares: `--config FILE` with `--config.a.b=value` overrides, and errors
as one line on stderr with exit code 2 (`--debug` shows the traceback instead).

    parser = ArgumentParser(prog=..., description=__doc__)
    add_config_flags(parser)
    args, overrides = parse_args(parser, argv)      # overrides: ["model.num_experts=16", ...]
    cfg = load_config(args.config, overrides)        # typed, validated psreg_jax.config.Config

The commands import the library inside their functions, after the arguments are parsed: `--help`
and a bad flag answer without starting JAX, and `default_xla_flags()` runs before JAX starts.
"""

from __future__ import annotations

import argparse
import sys
from typing import Callable

CONFIG_PREFIX = "--config."


class ArgumentParser(argparse.ArgumentParser):
    """argparse with usage errors as one line (`prog: error: ...`, exit 2); --help unchanged."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", argparse.RawDescriptionHelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message}\n")


def add_config_flags(parser: argparse.ArgumentParser, required: bool = True, default: str | None = None) -> None:
    parser.add_argument("--config", required=required and default is None, default=default,
                        help="experiment config file (configs/*.py); override any value with "
                             "--config.SECTION.KEY=VALUE (e.g. --config.model.num_experts=16)")
    parser.add_argument("--debug", action="store_true", help="show the full traceback on errors")


def parse_args(parser: argparse.ArgumentParser, argv=None) -> tuple[argparse.Namespace, list[str]]:
    """Split `--config.a.b=v` (or `--config.a.b v`) overrides from the other flags."""
    argv = list(sys.argv[1:] if argv is None else argv)
    overrides, rest, i = [], [], 0
    while i < len(argv):
        a = argv[i]
        if a.startswith(CONFIG_PREFIX):
            key = a[len(CONFIG_PREFIX):]
            if "=" not in key:
                if i + 1 >= len(argv):
                    parser.error(f"{a} needs a value ({a}=VALUE)")
                key, i = f"{key}={argv[i + 1]}", i + 1
            overrides.append(key)
        else:
            rest.append(a)
        i += 1
    return parser.parse_args(rest), overrides


def load_config(path, overrides=(), edit: Callable | None = None):
    """(surface ConfigDict, typed Config) of a config file with overrides applied; `edit(surface)`
    may change the surface first (what an entry point sets itself, e.g. the demo's data root)."""
    from psreg_jax.config import apply_overrides, load_config_file, translate

    surface = load_config_file(path)
    if edit is not None:
        edit(surface)
    apply_overrides(surface, overrides)
    return surface, translate(surface)


def error_types() -> tuple[type, ...]:
    """The errors an entry point reports in one line: bad input, not bugs."""
    from psreg_jax.checkpoints import CheckpointError
    from psreg_jax.checks import ConfigError
    from psreg_jax.data.fetch import FetchError

    return (ConfigError, CheckpointError, FetchError, ValueError, FileNotFoundError, FloatingPointError, KeyError,
            OSError)


def run_main(prog: str, main: Callable[[], int], debug: bool = False) -> int:
    """Run `main()`; known errors -> `prog: error: message` on stderr and 2, Ctrl-C -> 130."""
    if debug:
        return main()
    try:
        return main()
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    except error_types() as e:
        msg = str(e) if not isinstance(e, KeyError) else f"missing key {e}"
        line = "; ".join(part.strip() for part in msg.splitlines() if part.strip()) or type(e).__name__
        print(f"{prog}: error: {line}", file=sys.stderr)
        return 2


def run_script(main: Callable[[], int], caching_malloc: bool = True) -> None:
    """What every `python -m psreg_jax....` entry point and `psreg-*` command does: re-execute once
    with mimalloc preloaded (psreg_jax.runtime.allocator; PSREG_ALLOCATOR=system: off), then exit with
    main()'s status."""
    if caching_malloc:
        from psreg_jax.runtime.allocator import use_caching_malloc

        use_caching_malloc()
    sys.exit(main())
