"""Bad input is refused with a message naming the field, the value and what is allowed."""

import re

import numpy as np
import pytest
import torch

from srl_mpc_tensordict import evaluate, make_controller, make_env
from srl_mpc_tensordict import keys as K
from srl_mpc_tensordict.config import Formulation, ParamSpace, RobotLimits
from srl_mpc_tensordict.policy import PolicyNetworks, load_srl_mpc, save_policy_checkpoint

SQ = [[-0.2, -0.2], [0.2, -0.2], [0.2, 0.2], [-0.2, 0.2]]


def _robot(start, goal, foot=SQ):
    return {"start": start, "goal": goal, "footprint": foot}


# 1. checkpoints ------------------------------------------------------------------------------


def test_non_finite_or_missing_checkpoint_is_refused_at_load(tmp_path):
    nets = PolicyNetworks()
    name, param = list(nets.named_parameters())[3]
    with torch.no_grad():
        param[0] = float("inf")
    path = save_policy_checkpoint(tmp_path / "diverged.pt", nets, Formulation(), RobotLimits(),
                                  ParamSpace())
    with pytest.raises(ValueError, match=rf"{re.escape(str(path))}.*{re.escape(name)}.*not finite"):
        load_srl_mpc(path)
    with pytest.raises(ValueError, match=re.escape(name)):  # the registry loads the same way
        make_controller("srl_mpc", checkpoint=path)
    with torch.no_grad():
        param.fill_(float("nan"))
    save_policy_checkpoint(path, nets, Formulation(), RobotLimits(), ParamSpace())
    with pytest.raises(ValueError, match="not finite"):
        load_srl_mpc(path)
    missing = tmp_path / "nope.pt"
    with pytest.raises(FileNotFoundError, match=re.escape(str(missing))):
        make_controller("srl_mpc", checkpoint=missing)


# 2. unknown YAML keys ------------------------------------------------------------------------


def test_world_file_and_robot_entry_with_unknown_keys_are_refused(tmp_path):
    robot = "- {start: [1, 1, 0], goal: [9, 9], footprint: [[-0.2, -0.2], [0.2, -0.2], [0.2, 0.2]]}"
    typo = tmp_path / "typo.yaml"
    typo.write_text(f"robots:\n{robot}\nobstacle:\n- [[4, 4], [6, 4], [6, 6], [4, 6]]\n")
    with pytest.raises(ValueError, match=r"unknown keys \['obstacle'\]; allowed: \['obstacles', "
                                         r"'robots'\]"):
        make_env(str(typo))
    bad_robot = tmp_path / "robot.yaml"
    bad_robot.write_text("robots:\n- {start: [1, 1, 0], gaol: [9, 9], goal: [9, 9], "
                         "footprint: [[-0.2, -0.2], [0.2, -0.2], [0.2, 0.2]]}\n")
    with pytest.raises(ValueError, match=r"robot 0: unknown fields \['gaol'\]; allowed: "
                                         r"\['footprint', 'goal', 'start'\]"):
        make_env(str(bad_robot))
    good = tmp_path / "good.yaml"
    good.write_text(f"robots:\n{robot}\nobstacles:\n- [[4, 4], [6, 4], [6, 6], [4, 6]]\n")
    assert make_env(str(good)).base_env.n_obstacles == 1


# 3. starts and goals inside the workspace ----------------------------------------------------


@pytest.mark.parametrize("robot, match", [
    (_robot([1, 1, 0], [12, 5]), r"robot 1: goal=\[12, 5\] lies outside the workspace.*10\.0"),
    (_robot([1, 1, 0], [5, -0.1]), r"robot 1: goal=\[5, -0.1\] lies outside"),
    (_robot([-1, 1, 0], [5, 5]), r"robot 1: start=\[-1, 1, 0\] lies outside.*\[0, 10.0\]"),
])
def test_custom_start_or_goal_outside_the_workspace_is_refused(robot, match):
    with pytest.raises(ValueError, match=match):
        make_env("custom", robots=[_robot([8, 8, 0], [9, 2]), robot])


# 4. parked robots must not overlap -----------------------------------------------------------


def test_custom_goals_whose_parked_footprints_overlap_are_refused():
    with pytest.raises(ValueError, match="goals of robot 0 and robot 2 are too close"):
        make_env("custom", robots=[_robot([1, 1, 0], [5, 5]), _robot([9, 1, 0], [2, 8]),
                                   _robot([9, 9, 0], [5, 5])])
    # Squares of half-width 0.2 parked 0.45 m apart (both drive along +x): 0.05 m clearance.
    with pytest.raises(ValueError, match=r"robot 0 and robot 1 .*0\.050 m apart.*clearance_m=0.1"):
        make_env("custom", robots=[_robot([1, 5, 0], [8, 5]), _robot([1, 5.45, 0], [8, 5.45])])
    # 0.1 m clearance (the SPEC's) is allowed, as for robots that start parked on their goals.
    env = make_env("custom", robots=[_robot([1, 5, 0], [8, 5]), _robot([1, 5.5, 0], [8, 5.5]),
                                     _robot([5, 2, 0], [5, 2]), _robot([5, 2.5, 0], [5, 2.5])])
    assert env.base_env.n_robots == 4


# 5. λ of the fixed-parameter MPCs and Formulation field types --------------------------------


@pytest.mark.parametrize("name, field, value, match", [
    ("rule_mpc", "w_p", -1.0, r"w_p=-1.0 is outside the allowed range \[0.01, 1.0\]"),
    ("manual_mpc", "d_safe", -0.5, r"d_safe=-0.5 is outside the allowed range \[0.2, 1.0\]"),
    ("dist_mpc", "w_u", 20.0, r"w_u=20.0 is outside the allowed range \[0.1, 10.0\]"),
])
def test_out_of_range_lambda_is_refused(name, field, value, match):
    with pytest.raises(ValueError, match=match):
        make_controller(name, **{field: value})


def test_a_string_where_a_number_belongs_names_the_field_and_type():
    with pytest.raises(TypeError, match=r"w_p='one' must be a real number"):
        make_controller("manual_mpc", w_p="one")
    with pytest.raises(TypeError, match=r"Formulation: rho_obs='one' must be a real number"):
        make_controller("manual_mpc", rho_obs="one")
    with pytest.raises(TypeError, match=r"Formulation: horizon=5.0 must be an int"):
        Formulation(horizon=5.0)
    with pytest.raises(TypeError, match=r"Formulation: guard='yes' must be a bool"):
        Formulation(guard="yes")
    with pytest.raises(TypeError, match=r"static_d_safe_m='0.1' must be a real number .* or None"):
        Formulation(static_d_safe_m="0.1")
    assert Formulation(rho_obs=500, static_d_safe_m=None).rho_obs == 500  # an int is a number


# 6. make_env counts and seed -----------------------------------------------------------------


@pytest.mark.parametrize("kwargs, error, match", [
    ({"seed": -1}, ValueError, r"seed=-1 must be an int >= 0"),
    ({"seed": 1.5}, TypeError, r"seed=1.5 must be an int >= 0"),
    ({"n_robots": 0}, ValueError, r"n_robots=0 must be an int >= 1"),
    ({"n_robots": 2.5}, TypeError, r"n_robots=2.5 must be an int >= 1"),
    ({"num_envs": 0}, ValueError, r"num_envs=0 must be an int >= 1"),
    ({"num_envs": "2"}, TypeError, r"num_envs='2' must be an int >= 1"),
])
def test_make_env_refuses_bad_counts_and_seeds(kwargs, error, match):
    with pytest.raises(error, match=match):
        make_env("random_polygon", **{"n_robots": 3, **kwargs})


# 7. env.step without or with a misshapen action ----------------------------------------------


def test_step_without_or_with_a_misshapen_action_names_the_key_and_shape():
    env = make_env("random_polygon", n_robots=3, num_envs=2, seed=1)
    td = env.reset()
    with pytest.raises(KeyError, match=r"\('agents', 'action'\).*\(B, N, 2\) = \(2, 3, 2\)"):
        env.step(td.clone())
    td.set(K.ACTION, torch.zeros(2, 3, 3))
    with pytest.raises(ValueError, match=r"\('agents', 'action'\) has shape \(2, 3, 3\); "
                                         r"expected \(B, N, 2\) = \(2, 3, 2\)"):
        env.step(td)


# 8. evaluate's counts ------------------------------------------------------------------------


@pytest.mark.parametrize("kwargs, error, match", [
    ({"episodes": 1.5}, TypeError, r"evaluate: episodes=1.5 must be an int >= 1"),
    ({"episodes": 0}, ValueError, r"evaluate: episodes=0 must be an int >= 1"),
    ({"num_envs": 0}, ValueError, r"evaluate: num_envs=0 must be an int >= 1"),
    ({"num_envs": 2.0}, TypeError, r"evaluate: num_envs=2.0 must be an int >= 1"),
    ({"n_robots": 0}, ValueError, r"evaluate: n_robots=0 must be an int >= 1"),
])
def test_evaluate_refuses_bad_counts(kwargs, error, match):
    with pytest.raises(error, match=match):
        evaluate("manual_mpc", **{"n_robots": 3, "episodes": 2, "progress": False, **kwargs})


# 9. records do not depend on batching --------------------------------------------------------


def test_episode_records_do_not_depend_on_how_episodes_are_batched():
    kw = dict(n_robots=5, episodes=3, seed=100, progress=False)
    batched = evaluate("manual_mpc", num_envs=3, **kw).episodes
    alone = evaluate("manual_mpc", num_envs=1, **kw).episodes
    assert len({r["steps"] for r in alone}) > 1  # the worlds finish at different steps
    for a, b in zip(batched, alone):
        assert a.keys() == b.keys()
        for key in a:
            if isinstance(a[key], np.ndarray):
                assert np.array_equal(a[key], b[key]), (a["episode"], key)
            else:
                assert a[key] == b[key], (a["episode"], key, a[key], b[key])


@pytest.mark.parametrize("seed", [100, 1000, 2000, 9000])
def test_training_refuses_a_held_out_seed_family(seed):
    from srl_mpc_tensordict.training.config import TrainConfig

    with pytest.raises(ValueError, match=f"seed={seed} is a held-out family"):
        TrainConfig(seed=seed)


@pytest.mark.parametrize("val_seed", [100, 9000, 0])
def test_validation_refuses_the_paper_test_and_training_seeds(val_seed):
    from srl_mpc_tensordict.training.config import TrainConfig

    with pytest.raises(ValueError, match=f"val_seed={val_seed} must be a validation family"):
        TrainConfig(val_seed=val_seed)


def test_seed_families_resolve_by_name_and_refuse_bad_values():
    from srl_mpc_tensordict.seeds import FAMILIES, family_of, resolve_seed

    assert resolve_seed("test") == 9000 and resolve_seed("paper") == 100
    assert resolve_seed("17") == 17
    assert family_of(9000) == "test" and family_of(2000) == "validation" and family_of(3) == "train"
    assert len(set(FAMILIES.values())) == len(FAMILIES)  # disjoint
    for bad in ("tset", -1, 1.5, True):
        with pytest.raises(ValueError, match="seed="):
            resolve_seed(bad)
