"""One trajectory-transfer episode of Table I (paper III-D): Pick Mug, static camera, one seed.

``record_tt_demo`` records the task's one demonstration (the observer's image at v*_demo and the actor's
end-effector trajectory, believed poses); ``tt_episode`` resets a new scene, estimates the object's motion
Delta^C from matches between the demo image and the test image, carries the trajectory through the eq. 2-6
frame chain to the test scene and executes it. The record says how far each stage was off.

    python examples/trajectory_transfer.py
"""

import jax

from obact_jax.evaluate.grid import Cell, EpisodeSpec, episode_seed
from obact_jax.evaluate import record_tt_demo, tt_episode
from obact_jax.sim import noise


def main():
    calib = noise.sample_calibration(jax.random.PRNGKey(0))  # the robot's believed calibration (noisy)
    demo = record_tt_demo("pick_mug", calib)
    cell = Cell("tt", "static", False, "pick_mug")  # method, camera, occlusion, task
    rec = tt_episode(EpisodeSpec(cell, 0, episode_seed(0, cell, 0)), calib=calib, demo=demo).to_json()
    print(f"matches {rec['num_matches']}, RANSAC inliers {rec['num_inliers']}, pose valid {rec['pose_valid']}")
    print(f"Delta^C error: {1e3 * rec['delta_err_m']:.1f} mm, {rec['delta_err_deg']:.2f} deg; "
          f"key-part error {1e3 * rec['key_point_err_m']:.1f} mm")
    print(f"transferred trajectory error: {1e3 * rec['transfer_err_m']:.1f} mm, {rec['transfer_err_deg']:.2f} deg "
          f"({1e3 * rec['transfer_err_truedelta_m']:.1f} mm with the true Delta^C: calibration alone)")
    print(f"success {rec['success']} (progress {rec['progress']:.2f}, failure {rec['failure'] or 'none'})")


if __name__ == "__main__":
    main()
