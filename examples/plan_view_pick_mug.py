"""The whole active-vision loop (paper III-B and III-C) on Pick Mug with an occluder, as API calls.

Explore with both wrist cameras, assign observer / actor, reconstruct with 3DGS, score candidate views,
refine the best by eq. 7 and drive the observer there: ``plan_view`` does stages 1-8 and returns a
``ViewPlan``. ``obact demo`` is this with pictures and a timing table.

    python examples/plan_view_pick_mug.py
"""

import jax

from obact_jax.active import PipelineConfig, plan_view
from obact_jax.robot import record_demo_view
from obact_jax.sim import aloha, noise
from obact_jax.sim.render import SceneRenderer
from obact_jax.sim.tasks import TaskConfig, get_task


def main():
    task, cfg = get_task("pick_mug"), TaskConfig(occluders=True)
    ts, state = task.build(cfg), task.randomise(0, cfg)
    calib = noise.sample_calibration(jax.random.PRNGKey(0))  # what the robot believes about its cameras and bases
    renderer = SceneRenderer(ts.scene)
    demo = record_demo_view(task, ts, state, calib, renderer, aloha.wrist_camera()).obs  # the demo image at v*_demo
    plan = plan_view(task, ts, task.reset(ts, state), calib, demo, config=PipelineConfig.fast(), renderer=renderer,
                     seed=0)
    print(f"observer {plan.observer}, actor {plan.actor}; plan {'valid' if plan.valid else 'invalid: ' + plan.reason}")
    print(f"held-out PSNR of the 3DGS fit: {plan.heldout_psnr:.1f} dB")
    print(f"eq. 7 loss {plan.refine.initial_losses[plan.refine.start]:.3f} -> {plan.refine.loss:.3f}")
    if plan.reached is not None:
        best = plan.exploration.views[plan.best_exploration_view()].key_visibility
        print(f"key-part visibility: best exploration view {100 * best:.0f} %, reached view "
              f"{100 * plan.reached.key_visibility:.0f} %")
    print("stage seconds:", {k: round(v, 1) for k, v in plan.timings.items()})


if __name__ == "__main__":
    main()
