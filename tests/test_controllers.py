"""The controller registry: one config file per controller, user controllers by name."""

import pytest
import torch
from tensordict.nn import TensorDictModuleBase

from srl_mpc_tensordict import keys as K
from srl_mpc_tensordict.controllers import (
    CONTROLLERS,
    Controller,
    controller_config,
    controller_from_file,
    make_controller,
    register_controller,
)
from srl_mpc_tensordict.envs import make_env


def _actions(ctrl):
    env = make_env("random_polygon", n_robots=4, num_envs=2, seed=1000, **ctrl.env_kwargs())
    with torch.no_grad():
        return ctrl(env.reset()).get(K.ACTION)


@pytest.mark.parametrize("name", CONTROLLERS)
def test_each_controller_file_holds_its_config_types_defaults(name, repo_root):
    import dataclasses

    import yaml

    path = repo_root / "configs" / "controllers" / f"{name}.yaml"
    data = yaml.safe_load(path.read_text())
    defaults = {f.name: f.default for f in dataclasses.fields(controller_config(name))}
    # YAML has no tuples: a tuple default is written as a list.
    assert {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()
            if k not in ("controller", "formulation")} == defaults
    from_file = controller_from_file(path)
    assert from_file.name == name
    assert torch.equal(_actions(from_file), _actions(make_controller(name)))


def test_unknown_options_name_the_allowed_ones():
    with pytest.raises(ValueError, match=r"make_controller\('orca'\): unknown options \['foo'\]; "
                                         r"allowed: \['radius_margin_m'"):
        make_controller("orca", foo=1)
    with pytest.raises(ValueError, match=r"allowed: \['w_p', 'w_u', 'd_safe'\], plus 'formulation'"):
        make_controller("manual_mpc", foo=1)
    assert controller_config("rule_mpc")().d_safe == 0.3


def test_file_options_change_the_controller_and_overrides_win(tmp_path, repo_root):
    path = tmp_path / "slow.yaml"
    path.write_text("controller: manual_mpc\nw_u: 5.0\nv_ref_mps: 0.5\n")
    with pytest.raises(ValueError, match="unknown options"):  # v_ref is a RobotLimits field
        controller_from_file(path)
    path.write_text("controller: manual_mpc\nw_u: 5.0\n")
    assert not torch.equal(_actions(controller_from_file(path)), _actions(make_controller("manual_mpc")))
    assert torch.equal(_actions(controller_from_file(path, w_u=10.0)),
                       _actions(make_controller("manual_mpc")))
    path.write_text("w_u: 5.0\n")
    with pytest.raises(ValueError, match="'controller' key"):
        controller_from_file(path)
    with pytest.raises(FileNotFoundError, match="no such file"):
        controller_from_file(tmp_path / "missing.yaml")


class _Stand(TensorDictModuleBase):
    in_keys, out_keys = [K.STATE], [K.ACTION]

    def forward(self, td):
        td.set(K.ACTION, torch.zeros(*td.get(K.STATE).shape[:-1], 2))
        return td


def test_a_registered_controller_is_made_by_name():
    register_controller("stand_still", mpc=False)(
        lambda limits, **options: Controller("stand_still", _Stand(), limits=limits))
    try:
        ctrl = make_controller("stand_still")
        assert ctrl.name == "stand_still"
        assert torch.equal(_actions(ctrl), torch.zeros(2, 4, 2))
        with pytest.raises(ValueError, match="registered already"):
            register_controller("stand_still", mpc=False)(lambda limits: None)
    finally:
        from srl_mpc_tensordict import controllers

        controllers._BUILDERS.pop("stand_still")
    with pytest.raises(ValueError, match=r"controller='stand_still' is unknown; allowed: \["):
        make_controller("stand_still")


def test_formulation_stages_hold_only_their_own_fields():
    """Every Formulation field is read by at least one stage; each stage's value type holds
    exactly the fields whose metadata names it, with the Formulation's values."""
    import dataclasses

    from srl_mpc_tensordict.config import STAGE_OPTIONS, Formulation

    f = Formulation(gamma=0.5, guard_margin_m=0.01, detour_margin_m=0.2, ref_taper_m=0.5)
    for field in dataclasses.fields(Formulation):
        assert field.metadata["stages"], field.name
        assert set(field.metadata["stages"]) <= set(STAGE_OPTIONS), field.name
    for name, cls in STAGE_OPTIONS.items():
        opts = f.stage(name)
        assert isinstance(opts, cls)
        own = {fl.name for fl in dataclasses.fields(Formulation) if name in fl.metadata["stages"]}
        assert {fl.name for fl in dataclasses.fields(opts)} == own
        assert all(getattr(opts, k) == getattr(f, k) for k in own)
        with pytest.raises(dataclasses.FrozenInstanceError):
            opts.horizon = 3
    assert not hasattr(f.stage("qp"), "guard_margin_m")
    assert not hasattr(f.stage("guard"), "gamma")
    with pytest.raises(ValueError, match="name='planner' is unknown; allowed"):
        f.stage("planner")


def test_literal_reading_is_pinned_per_field():
    """The paper's literal reading (SPEC §4): path reference, ρ_obs 100, ω charged by w_u, no
    taper / turn / detour / guard / static d_safe; the rest as the defaults."""
    from srl_mpc_tensordict.config import Formulation

    lit = Formulation.literal()
    assert (lit.reference, lit.rho_obs, lit.omega_weight_scale, lit.ref_taper_m) == ("path", 100.0, 1.0, 0.0)
    assert (lit.avoid_turn_rad, lit.detour, lit.guard, lit.static_d_safe_m) == (0.0, False, False, None)
    assert (lit.horizon, lit.n_neighbors, lit.n_cbf, lit.hocbf_horizon, lit.gamma) == (5, 5, 3, 3, 0.9)
    assert Formulation.literal(gamma=0.5).gamma == 0.5


def test_each_stage_module_reads_its_own_options():
    from srl_mpc_tensordict.config import Formulation, GuardOptions, QPOptions
    from srl_mpc_tensordict.modules.guard import BrakeGuard
    from srl_mpc_tensordict.modules.mpc import SRLMPCModule
    from srl_mpc_tensordict.perception.perceiver import Perceiver

    f = Formulation(guard_margin_m=0.02)
    assert isinstance(SRLMPCModule(f).options, QPOptions)
    assert BrakeGuard.for_formulation(f)[0].margin_m == 0.02
    assert isinstance(f.stage("guard"), GuardOptions)
    p = Perceiver(1, 2, f)
    assert not hasattr(p, "formulation")
    assert p.reference_options.reference == f.reference and p.detour_options.detour == f.detour


def test_stall_switch_overrides_only_robots_stuck_for_patience_steps():
    # Three robots with learned λ rows; robot 0 stands still, robot 1 drives, robot 2 has arrived.
    # Robot 0 switches on the patience-th still step and keeps the switched λ for `hold` steps
    # after it moves again; the others keep their own λ throughout.
    from tensordict import TensorDict

    from srl_mpc_tensordict.modules.params import StallSwitch

    switched = (1.0, 0.1, 0.2)
    stage = StallSwitch(switched, patience=3, hold=2)
    learned = torch.tensor([[[0.5, 5.0, 0.3], [0.4, 4.0, 0.25], [0.3, 3.0, 0.2]]])

    def step(v0):
        td = TensorDict({K.STATE: torch.zeros(1, 3, 3), K.MPC_PARAMS: learned.clone(),
                         K.VELOCITY: torch.tensor([[[v0, 0.0], [0.8, 0.0], [0.0, 0.0]]]),
                         K.ARRIVED: torch.tensor([[[False], [False], [True]]])}, batch_size=[1])
        return stage(td).get(K.MPC_PARAMS)[0]

    rows = [step(v0) for v0 in (0.0, 0.0, 0.0, 0.0, 0.5, 0.5, 0.5)]
    uses = [bool(torch.equal(r[0], torch.tensor(switched))) for r in rows]
    assert uses == [False, False, True, True, True, False, False]
    for r in rows:
        assert torch.equal(r[1:], learned[0, 1:])
    for r, u in zip(rows, uses):
        if not u:
            assert torch.equal(r[0], learned[0, 0])


def test_srl_mpc_stall_switch_is_a_lambda_stage_and_refuses_a_bad_lambda():
    from srl_mpc_tensordict.modules.params import StallSwitch

    ctrl = make_controller("srl_mpc", stall_switch=True, stall_patience=5)
    stages = [m for m in ctrl.modules() if isinstance(m, StallSwitch)]
    assert len(stages) == 1 and stages[0].patience == 5
    assert not any(isinstance(m, StallSwitch) for m in make_controller("srl_mpc").modules())
    with pytest.raises(ValueError, match="w_u"):
        make_controller("srl_mpc", stall_switch=True, stall_lambda=(1.0, 20.0, 0.2))
    with pytest.raises(ValueError, match="stall_lambda"):
        make_controller("srl_mpc", stall_switch=True, stall_lambda=(1.0, 0.1))
