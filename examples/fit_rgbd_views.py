"""Reconstruct a simulated scene from three RGB-D views with 3D Gaussian Splatting; PSNR on a fourth view.

Three wrist-camera-like views of the Pick Mug table (MuJoCo) -> ``fit_gaussians`` -> the PSNR of the fit
rendered at a held-out view the fit never saw. This is gsplat's image fitting, with depth and few views.

    python examples/fit_rgbd_views.py
"""

import jax
import numpy as np

from obact_jax.geometry import host
from obact_jax.sim import aloha
from obact_jax.sim.render import SceneRenderer
from obact_jax.sim.tasks import TaskConfig, get_task
from obact_jax.splat import FitConfig, RenderConfig, fit_gaussians, heldout_psnr


def main():
    task = get_task("pick_mug")
    cfg = TaskConfig(occluders=False)
    ts, state = task.build(cfg), task.randomise(0, cfg)
    data = task.reset(ts, state)
    centre = state.T_world_obj[:3, 3]
    cam = aloha.wrist_camera(96, 72)
    renderer = SceneRenderer(ts.scene)

    poses, rgbs, depths = [], [], []
    for az in np.radians([150.0, 180.0, 210.0, 165.0]):  # around the mug, facing the robot; the last is held out
        eye = centre + 0.3 * np.array([np.cos(az), np.sin(az), 0.9])
        T = host.to_se3(host.look_at_np(eye, centre))
        view = renderer.render(data, T, intrinsics=cam, seg=False)
        poses.append(host.to_matrix(T)), rgbs.append(view.rgb), depths.append(view.depth)

    config = FitConfig(num_gaussians=1500, steps=25, render=RenderConfig(tile_capacity=512), lr_log_scales=0.03, lr_sh=0.03,
                       lr_opacity=0.1, scale_factor=0.7)
    result = fit_gaussians(jax.random.key(0), np.stack(rgbs[:3]), np.stack(depths[:3]),
                           host.to_se3(np.stack(poses[:3])), cam, config=config)
    print(f"fit: loss {float(result.losses[0]):.3f} -> {float(result.losses[-1]):.3f} over {config.steps} steps, "
          f"valid={bool(result.valid)}, tile overflow {int(result.num_overflow)}")
    psnr = heldout_psnr(result, cam, rgbs[3], host.to_se3(poses[3]), render=config.render)
    print(f"held-out PSNR: {float(psnr):.1f} dB")


if __name__ == "__main__":
    main()
