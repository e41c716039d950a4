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
    assert {k: v for k, v in data.items() if k not in ("controller", "formulation")} == defaults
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
