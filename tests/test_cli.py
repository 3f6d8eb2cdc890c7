"""The ``obact`` command line: subcommands and their options parse; bad options fail with a message."""

import pytest

from obact_jax.cli import build_parser, main
from obact_jax.evaluate.config import PROTOCOL


def test_help_and_version(capsys):
    assert main([]) == 0
    assert "demo" in capsys.readouterr().out
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0


def test_demo_and_eval_options_parse():
    p = build_parser()
    a = p.parse_args(["demo"])
    assert (a.command, a.task, a.seed, a.no_occluder, a.out) == ("demo", "pick_mug", 0, False, "obact_demo")
    a = p.parse_args(["eval", "--method", "tt", "--camera", "static,av", "--occlusion", "off,on", "--tasks", "all",
                      "--episodes", "3", "--seed", "1"])
    assert a.camera == ["static", "av"] and a.occlusion == ["off", "on"] and a.episodes == 3 and len(a.tasks) == 5


def test_bad_options_fail_with_a_message(capsys, tmp_path):
    with pytest.raises(SystemExit):
        main(["demo", "--task", "juggle"])
    assert "--task must be one of" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        build_parser().parse_args(["eval", "--camera", "moving"])
    with pytest.raises(SystemExit):  # BC needs its policies
        main(["eval", "--method", "bc", "--no-progress", "--out", str(tmp_path)])
    assert "--method bc needs --policy" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # one method per run
        main(["eval", "--method", "tt,bc", "--no-progress", "--out", str(tmp_path)])
    assert "one of tt, bc per run" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # a policy folder without the cells' policies
        main(["eval", "--method", "bc", "--policy", str(tmp_path), "--tasks", "pick_mug", "--no-progress",
              "--out", str(tmp_path / "e")])
    assert "no trained policy at" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # a value the config refuses is a usage error, not a traceback
        main(["eval", "--episodes", "0", "--no-progress"])
    assert "episodes must be an int >= 1" in capsys.readouterr().err


def test_eval_options_become_one_eval_config():
    from obact_jax.active.pipeline import PipelineConfig
    from obact_jax.cli import eval_config
    from obact_jax.evaluate import EvalConfig

    a = build_parser().parse_args(["eval", "--camera", "av", "--occlusion", "on", "--tasks", "pick_mug",
                                   "--episodes", "2", "--seed", "3", "--perfect-calibration", "--roles", "match"])
    assert eval_config(a) == EvalConfig(cameras=("av",), occlusions=(True,), tasks=("pick_mug",), episodes=2,
                                        seed=3, perfect_calibration=True, roles="match")
    assert eval_config(a).run_settings() == {"protocol": PROTOCOL, "seed": 3, "paired": True,
                                             "perfect_calibration": True, "reassign_actor": False, "roles": "match",
                                             "sensor_noise": "d405", "robots": 5, "distractors": "half",
                                             "pipeline_config": repr(PipelineConfig()), "policy": None,
                                             "bc_yaw": "paper",
                                             "calibration_error": None, "physics": "mujoco"}
    # the fair protocol's population, sensor noise and distractors are the defaults; each has its off switch
    b = build_parser().parse_args(["eval", "--robots", "1", "--sensor-noise", "off", "--distractors", "off"])
    cb = eval_config(b)
    assert (cb.robots, cb.sensor_noise, cb.distractors) == (1, "off", "off")
    assert eval_config(build_parser().parse_args(["eval", "--distractors", "all"])).distractors == "all"
    with pytest.raises(SystemExit):
        build_parser().parse_args(["eval", "--distractors", "some"])
    with pytest.raises(ValueError, match="robots"):
        eval_config(build_parser().parse_args(["eval", "--robots", "0"]))
    assert build_parser().parse_args(["demo"]).sensor_noise == "d405"
    assert eval_config(build_parser().parse_args(["eval", "--roles", "reach"])).roles == "reach"
    assert eval_config(build_parser().parse_args(["eval", "--bc-yaw", "static"])).bc_yaw == "static"
    with pytest.raises(SystemExit):
        build_parser().parse_args(["eval", "--bc-yaw", "full"])
    # TT's open-loop execution on MJX is an option (C MuJoCo is the default: faster on a CPU); BC refuses it
    assert eval_config(build_parser().parse_args(["eval", "--physics", "mjx"])).run_settings()["physics"] == "mjx"
    with pytest.raises(ValueError, match="physics"):
        EvalConfig(methods=("bc",), physics="mjx")
    with pytest.raises(ValueError, match="physics"):
        EvalConfig(physics="warp")
    from obact_jax.evaluate.config import PHYSICS
    from obact_jax.sim.tasks.rollout import PHYSICS as ROLLOUT_PHYSICS
    assert PHYSICS == ROLLOUT_PHYSICS  # the config names what the rollout runs (kept apart: no MuJoCo import)
