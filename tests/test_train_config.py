"""TrainConfig in sections: nested config files, and the flat files before them still load."""

import argparse

import pytest
import yaml

from srl_mpc_tensordict.training.config import (
    SECTIONS,
    TrainConfig,
    build_parser,
    config_from_args,
    flat_to_nested,
    nested_to_flat,
)

FLAT = """\
init_from: srl_mpc_tensordict/checkpoints/srl_mpc.pt
frames: 1300000
lambda0_w_p: 0.01
lambda0_w_u: 10.0
reward_progress: 1.0
reward_barrier: fixed
reward_timeout: 20.0
n_robots: 20
collector: multisync
frames_per_batch: 2000
val_robots: 25
run_name: srl-mpc-detour
detour: true
guard: false
formulation: default
"""


def _load(path, *flags):
    args = build_parser().parse_args(list(flags))
    return config_from_args(args, str(path))


def test_a_flat_config_file_loads_as_its_nested_conversion(tmp_path):
    flat, nested = tmp_path / "flat.yaml", tmp_path / "nested.yaml"
    flat.write_text(FLAT)
    nested.write_text(yaml.safe_dump(flat_to_nested(yaml.safe_load(FLAT))))
    converted = yaml.safe_load(nested.read_text())
    assert converted["reward"] == {"progress": 1.0, "barrier": "fixed", "timeout": 20.0}
    assert converted["formulation"] == {"preset": "default", "detour": True, "guard": False}
    assert converted["run"]["name"] == "srl-mpc-detour"
    a, b = _load(flat), _load(nested)
    assert a == b
    assert (a.reward_progress, a.frames, a.detour, a.guard) == (1.0, 1_300_000, True, False)
    assert _load(nested, "--lr", "1e-4").lr == 1e-4  # a flag wins over the file


def test_every_field_has_one_section_and_the_round_trip_is_exact():
    names = [n for group in SECTIONS.values() for n in group]
    assert sorted(names) == sorted(TrainConfig.__dataclass_fields__)
    cfg = TrainConfig(lr=1e-4, reward_stall=0.1, workers=3, val_seed=2000)
    assert TrainConfig(**nested_to_flat(cfg.to_nested())) == cfg


def test_committed_configs_are_nested_and_load(repo_root):
    for path in sorted((repo_root / "configs").glob("*.yaml")):
        data = yaml.safe_load(path.read_text())
        assert set(data) <= set(SECTIONS), path
        _load(path)


def test_unknown_sections_and_keys_are_refused(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("ppo:\n  learning_rate: 0.1\n")
    with pytest.raises(ValueError, match=r"unknown key ppo.learning_rate; allowed in ppo: .*'lr'"):
        _load(bad)
    bad.write_text("optimizer:\n  lr: 0.1\n")
    with pytest.raises(ValueError, match=r"unknown key 'optimizer'; allowed: the sections"):
        _load(bad)
    with pytest.raises(argparse.ArgumentTypeError):
        build_parser()._option_string_actions["--detour"].type("maybe")


def test_every_field_is_in_one_section_and_sections_read_back():
    import dataclasses

    from srl_mpc_tensordict.training.config import SECTIONS, TrainConfig

    names = [f for fs in SECTIONS.values() for f in fs]
    assert sorted(names) == sorted(f.name for f in dataclasses.fields(TrainConfig))
    cfg = TrainConfig(lr=1e-4, reward_stall=0.5, formulation="literal", workers=3)
    assert cfg.section("ppo").lr == 1e-4
    assert cfg.section("reward").stall == 0.5
    assert cfg.section("formulation").preset == "literal"
    assert cfg.section("collector").workers == 3
    with pytest.raises(ValueError, match="name='optim' is unknown; allowed"):
        cfg.section("optim")


def test_a_mix_is_a_cycle_of_stages_and_counts_its_batches():
    cfg = TrainConfig(mix="random_polygon:6:2, circular:4:1", num_envs=2, collector="sync",
                      frames_per_batch=100, frames=1000)
    assert cfg.stages() == [("random_polygon", 6, 2), ("circular", 4, 1)]
    turns = [cfg.stage_at(b) for b in range(6)]
    assert turns == [(0, "random_polygon", 6), (0, "random_polygon", 6), (1, "circular", 4),
                     (2, "random_polygon", 6), (2, "random_polygon", 6), (3, "circular", 4)]
    # Oracle: count batch by batch, each of whole world steps of its stage's N.
    frames, batches = 0, 0
    while frames < cfg.frames:
        n = cfg.stage_at(batches)[2]
        frames += -(-100 // (2 * n)) * 2 * n
        batches += 1
    assert cfg.total_batches == batches
    plain = TrainConfig(n_robots=7)
    assert plain.stages() == [("random_polygon", 7, 1)] and plain.stage_at(123) == (0, "random_polygon", 7)


@pytest.mark.parametrize("field, value, match", [
    ("mix", "random:6:2", "scenario 'random' is unknown; allowed"),
    ("mix", "random_polygon:6", "must be 'scenario:N:batches'"),
    ("mix", "random_polygon:0:1", "needs N >= 1 and batches >= 1"),
    ("mix", "random_polygon:x:1", "needs whole numbers"),
    ("mix", "custom:5:1", "scenario 'custom' is unknown"),
    ("val_cells", "random:6:2", "scenario 'random' is unknown; allowed"),
    ("val_cells", "random_polygon:6", "must be 'scenario:N:episodes'"),
    ("val_cells", "random_polygon:5:0", "needs N >= 1 and episodes >= 1"),
    ("val_cells", "traffic:x:4", "needs whole numbers"),
])
def test_a_bad_mix_or_validation_cell_is_refused(field, value, match):
    with pytest.raises(ValueError, match=match):
        TrainConfig(**{field: value})


def test_mix_scenarios_are_the_generated_scenarios():
    from srl_mpc_tensordict.envs.scenarios import SCENARIOS
    from srl_mpc_tensordict.training.config import TRAIN_SCENARIOS

    assert set(TRAIN_SCENARIOS) == set(SCENARIOS) - {"custom"}


def test_validation_cells_default_to_one_cell_and_parse_a_list():
    assert TrainConfig(val_robots=9, val_episodes=5).validation_cells() == [("random_polygon", 9, 5)]
    cfg = TrainConfig(val_cells="random_polygon:40:12, traffic:15:6")
    assert cfg.validation_cells() == [("random_polygon", 40, 12), ("traffic", 15, 6)]


def test_speed_options_reach_the_training_formulation():
    """``detour_keep_path`` and ``gsf_backend`` set the training env's (and so the exported
    policy's) Formulation; unset, the preset's values; a bad value is refused up front."""
    fast = TrainConfig(detour_keep_path=True, gsf_backend="torch").formulation_preset()
    assert fast.detour_keep_path is True and fast.gsf_backend == "torch"
    plain = TrainConfig().formulation_preset()
    assert plain.detour_keep_path is False and plain.gsf_backend == "shapely"
    with pytest.raises(ValueError, match="gsf_backend='geos'"):
        TrainConfig(gsf_backend="geos")


def test_guard_and_cap_options_reach_the_training_formulation():
    """``guard_fallback``, ``detour_margin_m`` and ``static_d_safe_m`` set the training env's
    Formulation from a config section or a flag (a float flag parses as a float); unset, the
    preset's; a bad value is refused up front with the field's name."""
    nested = yaml.safe_load("formulation:\n  guard_fallback: search\n  detour_margin_m: 0.0\n"
                            "  static_d_safe_m: 0.08\n")
    form = TrainConfig(**nested_to_flat(nested)).formulation_preset()
    assert (form.guard_fallback, form.detour_margin_m, form.static_d_safe_m) == ("search", 0.0, 0.08)
    plain = TrainConfig().formulation_preset()
    assert (plain.guard_fallback, plain.detour_margin_m, plain.static_d_safe_m) == ("brake", 0.1, 0.15)
    args = build_parser().parse_args(["--static-d-safe-m", "0.05", "--guard-fallback", "search"])
    cfg = config_from_args(args)
    assert cfg.static_d_safe_m == 0.05 and isinstance(cfg.static_d_safe_m, float)
    assert cfg.formulation_preset().guard_fallback == "search"
    with pytest.raises(ValueError, match="guard_fallback"):
        TrainConfig(guard_fallback="swerve")
    with pytest.raises(ValueError, match="static_d_safe_m"):
        TrainConfig(static_d_safe_m=-0.1)
