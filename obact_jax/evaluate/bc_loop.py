r"""The closed loop of behaviour cloning (§III-D "AV Behaviour Cloning"): the actor runs an ACT policy from the
observer's still wrist camera until the task succeeds or time runs out.

Every ``stride`` control steps (the dataset's policy rate), for a batch of episodes together:

1. each episode renders its observer's wrist camera at the policy's image size (sensor noise as the
   renderer has it), and reads its actor's encoders: the proprio is the actor's end-effector pose and
   gripper in the observer camera frame through the *believed* calibration (eq. 6, ``policy_io``);
2. one policy call for the whole batch gives each episode an action chunk (camera frame), and temporal
   ensembling (ACT's, ``imitation.act.temporal_ensemble``, vmapped) the action for this step;
3. the target goes to the actor's base with the believed camera pose ``T_A_C`` (fixed: the observer holds
   still), IK (believed kinematics, warm-started at the last command, one batched call) gives joint
   readings, and the command moves linearly there over the next ``stride`` control steps (a commanded
   reading puts the joint at reading - encoder offset, as ``Task.execute``);
4. the physics of each episode advances; the task's predicate (truth) scores it and ends it on success
   (scoring only: an episode counts once the task is done at some policy step, as ACT's simulated
   evaluations score it; nothing the policy or the controller computes reads it).

The welded tool of Hammer Nail / Insert Coin stays in the gripper until the commanded opening passes
``task.weld_gripper + WELD_RELEASE``: the fingers letting go, the one rule a physical grasp of a welded
stand-in needs.  Episodes that finish early keep their slot in the batch (the policy call keeps one shape),
their physics frozen.  Host-side numpy (4, 4) float64 poses, as ``sim.tasks``.
"""

from __future__ import annotations

import dataclasses
import functools
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from obact_jax.geometry import Camera, host
from obact_jax.imitation import policy_io
from obact_jax.imitation.act import ACTConfig, ensemble_init, policy_step, temporal_ensemble
from obact_jax.imitation.dataset import NormStats
from obact_jax.sim import aloha, control, noise
from obact_jax.sim.render import SceneRenderer
from obact_jax.sim.tasks import Task, TaskScene
from obact_jax.geometry.se3 import SE3
from obact_jax.sim import ik, kinematics
from obact_jax.sim.tasks.base import IK_DENSE

WELD_RELEASE = 0.1  # normalised opening past the welded tool's grip at which the fingers let go
ENSEMBLE_K = 0.01  # ACT's temporal-ensembling weight exp(-k i)


@dataclasses.dataclass(frozen=True, eq=False)
class BCPolicy:
    """A trained ACT policy and how it was trained to be used.  params / config / stats: the checkpoint
    (``imitation.checkpoint``); width, height: its images (the wrist camera at that size); stride: control
    steps per policy step; frame: "camera" (eq. 6) or "robot" (Table II's ablation); max_seconds: the time
    limit of an episode; task / camera_mode: what it was trained for (its dataset's; "" when unknown)."""

    params: dict
    config: ACTConfig
    stats: NormStats
    width: int
    height: int
    stride: int
    frame: str = "camera"
    max_seconds: float = 20.0
    task: str = ""
    camera_mode: str = ""

    def __post_init__(self):
        if self.frame not in ("camera", "robot"):
            raise ValueError(f"frame must be 'camera' or 'robot', got {self.frame!r}")
        if (self.config.image_width, self.config.image_height) != (self.width, self.height):
            raise ValueError(f"the policy's images are {self.config.image_width}x{self.config.image_height}, "
                             f"width x height say {self.width}x{self.height}")
        if (self.config.action_frame == "robot") != (self.frame == "robot"):
            raise ValueError(f"frame {self.frame!r} does not match the policy's action_frame "
                             f"{self.config.action_frame!r}")
        if isinstance(self.stride, bool) or not isinstance(self.stride, int) or self.stride < 1:
            raise ValueError(f"stride must be an int >= 1, got {self.stride!r}")
        if not self.max_seconds > 0:
            raise ValueError(f"max_seconds must be > 0, got {self.max_seconds}")

    @property
    def wrist_camera(self) -> Camera:
        """The wrist camera's intrinsics at the policy's image size."""
        return aloha.wrist_camera(self.width, self.height)

    @property
    def max_steps(self) -> int:
        """Policy steps in ``max_seconds``."""
        return int(np.ceil(self.max_seconds * aloha.CONTROL_HZ / self.stride))

    def chunks(self, images: np.ndarray, proprio: np.ndarray, camera_pose: np.ndarray | None) -> jax.Array:
        """One policy call: images (B, H, W, 3) uint8, proprio (B, 10), camera_pose (B, 9) (robot frame) ->
        action chunks (B, K, 10) in the policy's frame, physical units."""
        return policy_step(self.params, self.config, self.stats, images[:, None], proprio,
                           camera_pose if self.frame == "robot" else None)


@dataclasses.dataclass(frozen=True, eq=False)
class PolicyJob:
    """One episode's closed loop, from the physics ``data`` at the test view: ``task`` in scene ``ts``,
    ``actor`` acting from the still camera of ``observer`` (rendered by ``renderer``), on the robot
    ``calib`` (believed poses; its encoder error moves the true joints)."""

    task: Task
    ts: TaskScene
    data: mujoco.MjData
    renderer: SceneRenderer
    calib: noise.Calibration
    actor: str
    observer: str


@dataclasses.dataclass(frozen=True)
class PolicyStage:
    """The closed loop's record.  success / progress / max_progress: truth (the task's predicate and dense
    progress at the end, and the most progress reached); steps: policy steps run; seconds: simulated s;
    ik_ok: fraction of policy steps whose IK target was reached (believed); timeout: it ran out of time;
    stable: no physics blow-up; released: a welded tool was let go; wall_s: this episode's share of the
    batch's wall time."""

    success: bool
    progress: float
    max_progress: float
    steps: int
    seconds: float
    ik_ok: float
    timeout: bool
    stable: bool
    released: bool
    wall_s: float

    def to_json(self) -> dict:
        return {"success": self.success, "progress": self.progress, "max_progress": self.max_progress,
                "policy_steps": self.steps, "policy_seconds": self.seconds, "ik_ok": self.ik_ok,
                "timeout": self.timeout, "stable": self.stable, "released": self.released,
                "policy_wall_s": self.wall_s}


@functools.lru_cache(maxsize=8)
def _ensemble_fn(k: float):
    return jax.jit(jax.vmap(lambda s, c: temporal_ensemble(s, c, k)))


def _ik(T_base_ee: np.ndarray, q_init: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The execution's dense IK (``IK_DENSE``: one seed, warm-started) for (B, 4, 4) targets in the actor's
    base: (q (B, 6) readings, ok (B,)).  Called directly rather than through ``solve_dense``, whose fixed
    256-row chunks would be mostly padding here."""
    params = kinematics.ArmParams(SE3.identity(), kinematics.T_ee_cam())
    r = ik.solve_ik(jax.random.PRNGKey(0), host.to_se3(T_base_ee), params, q_init=q_init, config=IK_DENSE)
    return np.asarray(r.q, np.float64), np.asarray(r.feasible)


def _stable(data: mujoco.MjData) -> bool:
    return int(data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number) == 0 and bool(np.isfinite(data.qpos).all())


def run_policy(jobs: list[PolicyJob], policy: BCPolicy, *, max_steps: int | None = None,
               ensemble_k: float = ENSEMBLE_K, on_step=None) -> list[PolicyStage]:
    """Run ``policy`` on every job together (module docstring) for at most ``max_steps`` policy steps
    (default ``policy.max_steps``); each job's ``data`` is advanced.  Returns one PolicyStage per job.
    The batch's result equals running each job alone (the policy and IK are per row).  on_step: called
    with (job index, data) before the first policy step and after each policy step of a live job (e.g. to
    film it at the policy rate; it must not change the physics)."""
    if not jobs:
        return []
    steps = policy.max_steps if max_steps is None else int(max_steps)
    if steps < 1:
        raise ValueError(f"max_steps must be >= 1, got {max_steps!r}")
    t_start = time.perf_counter()
    b, stride, cam = len(jobs), policy.stride, policy.wrist_camera
    sc = [j.ts.scene for j in jobs]
    off = np.stack([np.asarray(j.calib.encoder_offset[j.actor], np.float64) for j in jobs])
    T_A_C = np.stack([policy_io.camera_in_actor_base(j.calib, j.observer, j.actor,
                                                      j.data.qpos[s.arm_qpos_adr[j.observer]])
                      for j, s in zip(jobs, sc)])
    cam_vec = np.stack([policy_io.pose_vector(T) for T in T_A_C]).astype(np.float32)
    # the last command: the encoder readings of where the actor stands, and its gripper target
    q_cmd = np.stack([j.data.qpos[s.arm_qpos_adr[j.actor]] for j, s in zip(jobs, sc)]) + off
    g_cmd = np.array([float(control.gripper_opening(j.data.ctrl[s.arm_ctrl_adr[j.actor][6]]))
                      for j, s in zip(jobs, sc)])
    weld = [j.ts.ext.weld_ids.get((j.task.welded, j.actor)) if j.task.welded else None for j in jobs]
    released = np.zeros(b, bool)
    ens = jax.vmap(lambda _: ensemble_init(policy.config.chunk_size, policy.config.action_dim))(jnp.arange(b))
    ensemble = _ensemble_fn(float(ensemble_k))
    done = np.zeros(b, bool)
    success = np.zeros(b, bool)
    stable = np.ones(b, bool)
    max_prog = np.array([float(j.task.progress(j.ts, j.data)) for j in jobs])
    ran = np.zeros(b, int)
    ik_hits = np.zeros(b, int)
    images = np.zeros((b, policy.height, policy.width, 3), np.uint8)
    q_read = q_cmd.copy()
    opening = np.zeros(b)
    if on_step is not None:
        for i, j in enumerate(jobs):
            on_step(i, j.data)
    for _ in range(steps):
        live = np.nonzero(~done)[0]
        if live.size == 0:
            break
        for i in live:
            j, s = jobs[i], sc[i]
            images[i] = policy_io.policy_image(j.renderer, j.ts, j.data, j.observer, cam)
            q_read[i] = j.data.qpos[s.arm_qpos_adr[j.actor]] + off[i]
            opening[i] = policy_io.finger_opening(s, j.data, j.actor)
        # the whole batch in one FK call (finished rows keep their last values: one shape)
        proprio = policy_io.proprio_vector(q_read, opening, T_A_C).astype(np.float32)
        prop_in = proprio if policy.frame == "camera" else policy_io.to_robot_frame(proprio, T_A_C)
        chunk = policy.chunks(images, prop_in, cam_vec)
        action, ens = ensemble(ens, chunk)
        action = np.asarray(action, np.float64)
        T_target, g_new = policy_io.action_target(action, T_A_C, policy.frame)
        q_new, ok = _ik(T_target, q_cmd)
        for i in live:
            j, s = jobs[i], sc[i]
            ran[i] += 1
            ik_hits[i] += int(ok[i])
            q_to = q_new[i] if ok[i] else q_cmd[i]  # an unreachable target: hold the last command
            g_to = float(np.clip(g_new[i], 0.0, 1.0))
            ctrl = j.data.ctrl.copy()
            for k in range(1, stride + 1):
                a = k / stride
                ctrl[s.arm_ctrl_adr[j.actor][:6]] = (1 - a) * q_cmd[i] + a * q_to - off[i]
                g = (1 - a) * g_cmd[i] + a * g_to
                ctrl[s.arm_ctrl_adr[j.actor][6]] = control.gripper_target(g)
                if weld[i] is not None and not released[i] and g > j.task.weld_gripper + WELD_RELEASE:
                    j.data.eq_active[weld[i]] = 0
                    released[i] = True
                control.control_step(s, j.data, ctrl)
            q_cmd[i], g_cmd[i] = q_to, g_to
            if on_step is not None:
                on_step(int(i), j.data)
            max_prog[i] = max(max_prog[i], float(j.task.progress(j.ts, j.data)))
            stable[i] = _stable(j.data)
            if not stable[i]:
                done[i] = True
            elif j.task.success(j.ts, j.data):
                success[i] = done[i] = True
    wall = (time.perf_counter() - t_start) / b
    return [PolicyStage(success=bool(success[i]), progress=float(j.task.progress(j.ts, j.data)),
                        max_progress=float(max_prog[i]), steps=int(ran[i]),
                        seconds=float(ran[i] * stride / aloha.CONTROL_HZ),
                        ik_ok=float(ik_hits[i] / max(ran[i], 1)), timeout=bool(not done[i]), stable=bool(stable[i]),
                        released=bool(released[i]), wall_s=float(wall)) for i, j in enumerate(jobs)]


__all__ = ["BCPolicy", "ENSEMBLE_K", "PolicyJob", "PolicyStage", "WELD_RELEASE", "run_policy"]
