"""Every entry point reports a bad value, an unknown key or a missing file in one line, exit 2."""

import subprocess
import sys

import pytest

from psreg_jax.checks import ConfigError
from psreg_jax.config import apply_overrides, base_config, config_from_json, load_config_file, translate

from conftest import REPO

TEST_CONFIG = str(REPO / "configs" / "test.py")


def _run(command, *args):
    """A command as the psreg-* script runs it (psreg_jax.cli.COMMAND; train: python -m psreg_jax.train)."""
    module = "psreg_jax.train" if command == "train" else f"psreg_jax.cli.{command}"
    return subprocess.run([sys.executable, "-m", module, *map(str, args)], capture_output=True, text=True,
                          timeout=300)


CASES = {
    "evaluate-missing-config": (("evaluate", "--config", "/no/such.py", "--methods", "icp"),
                                "config file not found: /no/such.py"),
    "evaluate-unknown-key": (("evaluate", "--config", TEST_CONFIG, "--config.eval.max_pair=3", "--methods", "icp"),
                             "unknown config key eval.max_pair (did you mean eval.max_pairs?)"),
    "evaluate-bad-value": (("evaluate", "--config", TEST_CONFIG, "--set", "eval.ransac_distance=-1",
                            "--methods", "icp"), "eval.ransac_distance = -1.0: must be > 0"),
    "evaluate-bad-flag": (("evaluate", "--config", TEST_CONFIG, "--max-pairs", "0"), "--max-pairs must be >= 1"),
    "evaluate-model-and-checkpoint": (("evaluate", "--config", TEST_CONFIG, "--model", "objects", "--checkpoint",
                                       "{tmp}/x.psreg"), "give one of --workdir, --checkpoint and --model"),
    "demo-bad-value": (("demo", "--config.model.num_experts=0", "--workdir", "{tmp}"),
                       "model.num_experts = 0: must be >= 1"),
    "demo-missing-config": (("demo", "--config", "/no/such.py", "--workdir", "{tmp}"), "config file not found"),
    "export-missing-workdir": (("export", "--workdir", "{tmp}/none", "--out", "{tmp}/x.psreg"), "no checkpoints in"),
    "export-missing-reference": (("export", "--geotransformer", "{tmp}/w.pth", "--reference-config", "{tmp}/c.json",
                                  "--out", "{tmp}/x.psreg"), "--reference-config: "),
    "register-bad-value": (("register", "a.npy", "b.npy", "--iterations", "0"), "--iterations must be >= 1"),
    "train-missing-workdir": (("train", "--config", TEST_CONFIG), "the following arguments are required: --workdir"),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_one_line_and_exit_2(case, tmp_path):
    (module, *args), message = CASES[case]
    res = _run(module, *[a.replace("{tmp}", str(tmp_path)) if isinstance(a, str) else a for a in args])
    assert res.returncode == 2, res.stderr
    assert message in res.stderr, res.stderr
    assert len(res.stderr.strip().splitlines()) == 1 and "Traceback" not in res.stderr
    assert not (tmp_path / "x.psreg").exists() and not (tmp_path / "checkpoints").exists()


def test_debug_shows_the_traceback(tmp_path):
    res = _run("train", "--config", TEST_CONFIG, "--workdir", tmp_path, "--config.model.num_experts=0", "--debug")
    assert res.returncode != 0 and "Traceback" in res.stderr and "ConfigError" in res.stderr


# ---- the typed config itself


def test_every_config_file_translates_and_round_trips():
    paths = [p for p in sorted((REPO / "configs").glob("*.py")) if "def get_config" in p.read_text()]
    assert len(paths) > 10 and not any(p.name == "common.py" for p in paths)
    for path in paths:
        cfg = translate(load_config_file(path))
        again = translate(config_from_json(cfg.surface().to_json()))
        assert again == cfg, path.name
        assert cfg.model.geometry is cfg.pyramid or cfg.model.geometry == cfg.pyramid


def test_geometry_is_set_once_and_derived():
    cfg = translate(load_config_file(REPO / "configs" / "modelnet.py"))
    # the reference derives radius 2.5 v and sigma 2.0 v from the voxel (spec 2.2 / 2.5)
    assert cfg.model.init_radius == pytest.approx(0.125) and cfg.model.kernel_sigma == pytest.approx(0.1)
    assert cfg.model.num_points_in_patch == cfg.pyramid.patch_size == 128 and cfg.model.fine_stage == 0
    c = apply_overrides(base_config(), ["pyramid.patch_size=32"])
    assert translate(c).model.num_points_in_patch == 32  # one place to change it
    # the old duplicate names are aliases that must agree
    c = apply_overrides(base_config(), ["model.num_points_in_patch=64"])
    assert translate(c).pyramid.patch_size == 64
    with pytest.raises(ConfigError, match="model.num_points_in_patch = 32 disagrees with pyramid.patch_size = 64"):
        translate(apply_overrides(base_config(), ["model.num_points_in_patch=32"]))
    with pytest.raises(ConfigError, match="model.init_radius = 0.07 disagrees with pyramid.init_radius = 0.0625"):
        translate(apply_overrides(base_config(), ["model.init_radius=0.07"]))


@pytest.mark.parametrize("override, message", [
    ("model.num_heads=3", "model.num_heads = 3: must divide model.transformer_hidden_dim = 256"),
    ("model.group_norm=5", "model.group_norm = 5: must divide model.init_dim / 2 = 32"),
    ("model.moe_layers=(1,)", "model.moe_layers = (1,): must index self blocks of model.blocks"),
    ("model.moe_dispatcher='scatter'", "model.moe_dispatcher = 'scatter': must be one of 'index', 'einsum'"),
    ("pyramid.neighbor_limits=(38, 36)", "pyramid.neighbor_limits = (38, 36): needs one entry per stage (4)"),
    ("pyramid.bucket_growth=1.0", "pyramid.bucket_growth = 1.0: must be > 1.0"),
    ("data.p_keep=(0.7, 1.5)", "data.p_keep = 1.5: must be <= 1.0"),
    ("prior.eval_source='ransac'", "prior.eval_source = 'ransac': must be one of"),
    ("loss.log_scale=0", "loss.log_scale = 0.0: must be > 0"),
    ("train.eval_every=0", "train.eval_every = 0: must be >= 1"),
])
def test_values_are_checked_at_load(override, message):
    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(")", r"\)")):
        translate(apply_overrides(base_config(), [override]))


def test_a_psmoe_config_without_a_prior_source_is_refused():
    with pytest.raises(ConfigError, match="model.moe = 'prior' needs a prior source"):
        translate(apply_overrides(base_config(), ["model.moe='prior'"]))


def test_compile_cache_setting(monkeypatch, tmp_path):
    from psreg_jax.runtime.compile_cache import resolve_cache_dir

    monkeypatch.delenv("PSREG_COMPILE_CACHE", raising=False)
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path / "jax"))
    assert resolve_cache_dir("auto") == tmp_path / "jax"  # JAX's own setting is respected
    monkeypatch.setenv("PSREG_COMPILE_CACHE", str(tmp_path / "ours"))
    assert resolve_cache_dir("auto") == tmp_path / "ours"  # ours first
    monkeypatch.setenv("PSREG_COMPILE_CACHE", "off")
    assert resolve_cache_dir("auto") is None
    monkeypatch.delenv("PSREG_COMPILE_CACHE")
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR")
    monkeypatch.setenv("PSREG_CACHE", str(tmp_path / "cache"))
    assert resolve_cache_dir("auto") == tmp_path / "cache" / "xla"
    assert resolve_cache_dir("off") is None and resolve_cache_dir("") is None
    assert resolve_cache_dir(str(tmp_path / "x")) == tmp_path / "x"
    assert translate(apply_overrides(base_config(), ["compile_cache='off'"])).compile_cache == "off"


def test_entry_points_turn_ynn_fusions_off_unless_told_otherwise(monkeypatch):
    from psreg_jax.runtime.compile_cache import default_xla_flags

    monkeypatch.delenv("PSREG_XLA_FLAGS", raising=False)
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
    assert default_xla_flags() == "--xla_force_host_platform_device_count=2 --xla_cpu_experimental_ynn_fusion_type="
    assert default_xla_flags().count("ynn") == 1  # idempotent
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_experimental_ynn_fusion_type=dot")
    assert default_xla_flags() == "--xla_cpu_experimental_ynn_fusion_type=dot"  # the user's value wins
    monkeypatch.delenv("XLA_FLAGS")
    monkeypatch.setenv("PSREG_XLA_FLAGS", "off")
    assert default_xla_flags() == "" and "XLA_FLAGS" not in __import__("os").environ
    # a real entry point sets it in its own process before JAX starts
    monkeypatch.delenv("PSREG_XLA_FLAGS")
    code = ("import importlib, os\n"
            "try:\n    importlib.import_module('psreg_jax.cli.train').main(['--help'])\n"
            "except SystemExit:\n    print(os.environ['XLA_FLAGS'])\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.stdout.strip().endswith("--xla_cpu_experimental_ynn_fusion_type="), out.stderr


def test_compile_cache_off_switch():
    import jax

    from psreg_jax.runtime.compile_cache import enable_compile_cache

    before = (jax.config.jax_enable_compilation_cache, jax.config.jax_compilation_cache_dir)
    try:
        assert enable_compile_cache("off") is None and not jax.config.jax_enable_compilation_cache
    finally:
        jax.config.update("jax_enable_compilation_cache", before[0])
        jax.config.update("jax_compilation_cache_dir", before[1])


def test_config_variants_and_the_old_names_of_the_ablation_configs():
    from psreg_jax.config import CONFIG_ALIASES, ConfigError, load_config_file

    for old, (target, variant) in CONFIG_ALIASES.items():
        assert not (REPO / "configs" / old).exists()
        via_old = load_config_file(REPO / "configs" / old)
        assert via_old.to_json_best_effort(sort_keys=True) == load_config_file(
            f"{REPO / 'configs' / target}:{variant}").to_json_best_effort(sort_keys=True)
        assert via_old.name == old.removesuffix(".py")
    assert load_config_file(REPO / "configs" / "3dmatch.py:peal").model.moe == "none"
    assert load_config_file(REPO / "configs" / "3dmatch.py:tau03").prior.tau_o == 0.3
    with pytest.raises(ConfigError, match="no variant 'nope'; it has bc, oc, peal"):
        load_config_file(REPO / "configs" / "3dmatch.py:nope")
    with pytest.raises(ConfigError, match="takes no variant"):
        load_config_file(REPO / "configs" / "demo.py:x")
