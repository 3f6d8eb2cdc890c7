"""Every script in examples/ runs and prints what its docstring promises; so does the README's usage block.

Each example runs in its own interpreter (as a user runs it), from a scratch folder so nothing is written into
the checkout. The slow ones (the MuJoCo loops and the fit, more than ~40 s of CPU here) run with -m slow.
"""

import os
import re
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
EXAMPLES = os.path.join(ROOT, "examples")
NUM = r"-?\d+(\.\d+)?"
# example -> regular expressions its output must match
EXPECTED = {
    "relative_pose_ransac.py": [r"scene 7: valid=True inliers=\d+/1000 err=" + NUM + " mm"],
    "render_pose_gradient.py": [r"loss at the perturbed pose: " + NUM, r"pose gradient \(tx ty tz rx ry rz\): \[",
                                r"loss after 20 Adam steps: " + NUM],
    "batched_render.py": [r"one batched call: \(64, 48, 64, 3\)", r"jax.vmap\(render\): \(64, 48, 64, 3\)",
                          r"max difference between the two: "],
    "refine_view.py": [r"start +pose error to the demo view: " + NUM + " cm",
                       r"refined +pose error to the demo view: " + NUM + " cm", r"eq. 7 loss " + NUM + " -> " + NUM],
    "custom_matcher.py": [r"best of 12 candidates: azimuth " + NUM, r"roles with ORB: observer left, actor right"],
    "fit_rgbd_views.py": [r"fit: loss " + NUM + " -> " + NUM + r" over \d+ steps, valid=True",
                          r"held-out PSNR: " + NUM + " dB"],
    "train_act_tiny.py": [r"recorded \d+ frames", r"training loss: \[", r"step 2: ensembled action xyz"],
    "trajectory_transfer.py": [r"RANSAC inliers \d+, pose valid True", r"Delta\^C error: " + NUM + " mm",
                               r"transferred trajectory error: " + NUM + " mm", r"success (True|False)"],
    "evaluate_many_scenes.py": [r"8 scenes on 2 device\(s\); images \(8, 1, 48, 64, 3\), actions \(8, 8, 14\)",
                                r"scene 0 on cpu:0: left gripper ends " + NUM + " cm from its target",
                                r"scene 7 on cpu:1: left gripper ends " + NUM + " cm from its target"],
    "plan_view_pick_mug.py": [r"observer (left|right), actor (left|right); plan valid",
                              r"held-out PSNR of the 3DGS fit: " + NUM + " dB", r"eq. 7 loss " + NUM + " -> " + NUM,
                              r"stage seconds: \{"],
}
# examples run with extra environment: two CPU devices for the sharded one
ENV = {"evaluate_many_scenes.py": {"XLA_FLAGS": "--xla_force_host_platform_device_count=2"}}
SLOW = {"refine_view.py", "fit_rgbd_views.py", "train_act_tiny.py", "trajectory_transfer.py", "plan_view_pick_mug.py"}


def _run(args, tmp_path, timeout=1800, extra_env=None):
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""), MUJOCO_GL="egl",
               **(extra_env or {}))
    out = subprocess.run([sys.executable, *args], cwd=tmp_path, env=env, capture_output=True, text=True,
                         timeout=timeout)
    assert out.returncode == 0, f"exit {out.returncode}\n{out.stdout[-2000:]}\n{out.stderr[-4000:]}"
    return out.stdout


def test_every_example_is_tested():
    assert set(EXPECTED) == {f for f in os.listdir(EXAMPLES) if f.endswith(".py")}


def test_examples_are_short_and_have_main():
    for name in EXPECTED:
        with open(os.path.join(EXAMPLES, name)) as f:
            text = f.read()
        assert len(text.splitlines()) < 60, name
        assert "def main()" in text and 'if __name__ == "__main__":\n    main()' in text, name


@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.slow) if n in SLOW else n for n in EXPECTED])
def test_example_runs(name, tmp_path):
    stdout = _run([os.path.join(EXAMPLES, name)], tmp_path, extra_env=ENV.get(name))
    for pattern in EXPECTED[name]:
        assert re.search(pattern, stdout), f"{name}: no line matching {pattern!r} in\n{stdout}"


def test_readme_usage_block_runs(tmp_path):
    with open(os.path.join(ROOT, "README.md")) as f:
        blocks = re.findall(r"```python\n(.*?)```", f.read(), re.S)
    assert len(blocks) == 1, "the README has one python usage block"
    (tmp_path / "readme_block.py").write_text(blocks[0])
    stdout = _run(["readme_block.py"], tmp_path)
    assert re.search(r"\[\s*" + NUM, stdout), stdout  # the printed pose gradient
