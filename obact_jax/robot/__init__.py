"""The robot layer between the simulator and the method: what the robot can do and what it believes.

The method (``active``, ``evaluate``) reaches MuJoCo through this package:

    tools = SceneTools.open(ts, sensor)                                  # renderer + collision checker
    demo = record_demo_view(task, ts, state, calib, tools.renderer, camera)   # v*_demo: .obs, .data
    q_cmd, ok, pos_err, rot_err = camera_ik(calib, arm, T_world_cam)     # believed IK: encoder readings
    q = true_joints(calib, arm, q_cmd[0])                                 # where the joints really go
    world = PerceivedChecker(ts.scene, calib)                              # robot + table (+ map)
    plans = plan_moves(world, data, {arm: q})                             # collision-checked paths
    drive(task, ts, data, {arm: plans[arm].path})                        # through the physics, 50 Hz
    obs = capture(tools.renderer, task, ts, data, calib, arm, camera)     # Observation, reported pose
    world = world.add_capture(obs, world.planning_qpos(data))            # the map grows with the views

Planning reads no simulator pose: ``PerceivedChecker`` (``robot.world``) holds the robot's own model at its
believed joints, the table and an occupancy map of the depth captures; ``tools.checker`` (simulator truth)
stays for diagnostics (``PipelineConfig.planner_world = "truth"``).

Calibration (``sim.noise``): IK and every reported pose use the *believed* hand-eye and base poses and the
encoder readings; the simulator's truth only renders and scores (``Observation.T_world_cam_true``).
"""

from obact_jax.robot.capture import capture
from obact_jax.robot.demo_view import DemoView, DemoViewUnreachable, record_demo_view
from obact_jax.robot.kinematics import (
    IK_LOCAL, believed_base_to_base, believed_ee_base, camera_ik, reported_camera_pose, true_camera_pose, true_joints,
)
from obact_jax.robot.motion import drive, plan_moves, planning_joints, planning_qpos, servo_targets
from obact_jax.robot.observation import Observation, object_label_ids
from obact_jax.robot.scene import SceneTools
from obact_jax.robot.world import (
    PLANNER_WORLDS, HeldTool, MapConfig, OccupancyMap, PerceivedChecker, held_tool, task_held_tool,
)

__all__ = [
    "Observation", "object_label_ids", "SceneTools",
    "IK_LOCAL", "camera_ik", "true_joints", "reported_camera_pose", "true_camera_pose", "believed_ee_base",
    "believed_base_to_base", "plan_moves", "drive", "capture", "DemoView", "DemoViewUnreachable", "record_demo_view",
    "planning_qpos", "planning_joints", "servo_targets", "PLANNER_WORLDS", "MapConfig", "OccupancyMap",
    "PerceivedChecker", "HeldTool", "held_tool", "task_held_tool",
]
