"""Collision-checked joint-space motion for one arm, and its execution on the physics.

A path is the straight line in joint space from the current configuration to a goal (e.g. an IK
solution), sampled so no joint moves more than ``max_joint_step`` between checks.  Each sample is checked
with MuJoCo's own collision detection (kinematics + narrow phase on the primitive geoms): a contact that
involves the robot (arm-arm, arm-table, arm-object) and penetrates deeper than ``penetration_tol`` makes
the sample invalid, unless its label pair is allowed (e.g. the gripper and the object it holds).  If the
direct line collides, fixed detours are tried (through the home configuration, then rising over the
obstacle), and last a seeded RRT-Connect search in joint space; ``valid=False`` when none is free.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import zlib

import mujoco
import numpy as np

from obact_jax.sim import aloha
from obact_jax.sim.aloha import AlohaScene


@dataclasses.dataclass(frozen=True)
class MotionConfig:
    """max_joint_step: rad between collision checks.  penetration_tol: m of overlap tolerated.
    max_joint_speed: rad/s when a path is executed.  via_home: try the home pose as a via point.
    via_lift: when that fails too, rise first (the shoulder turned back by this many rad), cross over, and
    come down to the goal (0 = off): an arm starting right beside an obstacle, e.g. an occluder next to an
    exploration pose, sweeps its gripper through it on both the straight and the via-home line.
    rrt_iters: when every fixed route collides, this many RRT-Connect iterations (0 = off).  Seen on
    occluded Pick Mug (seeds 1 and 37): the gripper starts beside an occluder and all three fixed routes
    sweep through it on the way to a free goal.  rrt_step: rad, the largest joint move of one tree
    extension.  rrt_margin: rad the sampling box reaches beyond the start and goal joints (keeps a detour
    near the direct line rather than anywhere in the joint ranges)."""

    max_joint_step: float = 0.02
    penetration_tol: float = 1e-4
    max_joint_speed: float = 1.0
    via_home: bool = True
    via_lift: float = 0.35
    rrt_iters: int = 300
    rrt_step: float = 0.3
    rrt_margin: float = 0.8

    def __post_init__(self):
        if not (self.max_joint_step > 0 and self.max_joint_speed > 0 and self.penetration_tol >= 0):
            raise ValueError("max_joint_step and max_joint_speed must be > 0, penetration_tol >= 0")
        if not (isinstance(self.rrt_iters, int) and self.rrt_iters >= 0 and self.rrt_step > 0
                and self.rrt_margin >= 0):
            raise ValueError("rrt_iters must be an int >= 0, rrt_step > 0 and rrt_margin >= 0, got "
                             f"{self.rrt_iters}, {self.rrt_step}, {self.rrt_margin}")


@dataclasses.dataclass(frozen=True)
class MotionPlan:
    """path: (T, 6) float64 joint waypoints (first = start, last = goal); valid: no collision on it.
    collision_index: first colliding waypoint of the direct line (-1 if none); collisions: label pairs
    seen there."""

    arm: str
    path: np.ndarray
    valid: bool
    collision_index: int
    collisions: tuple


_ROBOT_PARTS = ("arm", "gripper", "camera")


class CollisionChecker:
    """Checks full configurations (qpos) of a scene for robot contacts.  Holds a scratch MjData.

    allowed_pairs: label pairs, e.g. (('left/gripper', 'mug'),), whose contacts do not count.
    """

    def __init__(self, scene: AlohaScene, allowed_pairs=(), config: MotionConfig = MotionConfig()):
        self.scene = scene
        self.config = config
        # A copy of the model with robot-robot contacts switched on (the physics may leave them off).
        self._model = copy.copy(scene.model)
        robot_geom = self._model.geom_contype == 2
        self._model.geom_conaffinity[robot_geom] |= 2
        # The broadphase filters body pairs by these compile-time unions of their geoms' bits.
        robot_body = np.unique(self._model.geom_bodyid[robot_geom])
        self._model.body_conaffinity[robot_body] |= 2
        self._data = mujoco.MjData(self._model)
        labels = scene.labels
        for pair in allowed_pairs:
            if len(pair) != 2 or any(p not in labels for p in pair):
                raise ValueError(f"allowed_pairs must hold pairs of labels from {labels}, got {pair!r}")
        self._allowed = {frozenset(p) for p in allowed_pairs}
        self._robot = np.array([("/" in l and l.split("/", 1)[1] in _ROBOT_PARTS) for l in labels])

    def contacts(self, qpos: np.ndarray) -> list[tuple[str, str, float]]:
        """Robot contacts of a configuration: [(label1, label2, dist)], dist < -penetration_tol."""
        m, d = self._model, self._data
        qpos = np.asarray(qpos, np.float64)
        if qpos.shape != (m.nq,):
            raise ValueError(f"qpos must have shape ({m.nq},), got {qpos.shape}")
        d.qpos[:] = qpos
        mujoco.mj_kinematics(m, d)
        mujoco.mj_collision(m, d)
        out = []
        gl = self.scene.geom_label
        for c in d.contact[: d.ncon]:
            if c.dist >= -self.config.penetration_tol:
                continue
            l1, l2 = int(gl[c.geom1]), int(gl[c.geom2])
            if not (self._robot[l1] or self._robot[l2]):
                continue  # object-table and object-object contacts are not the robot's business
            names = (self.scene.labels[l1], self.scene.labels[l2])
            if frozenset(names) in self._allowed:
                continue
            out.append((*names, float(c.dist)))
        return out

    def in_collision(self, qpos: np.ndarray) -> bool:
        return len(self.contacts(qpos)) > 0


def interpolate(q_start: np.ndarray, q_goal: np.ndarray, max_step: float) -> np.ndarray:
    """Straight joint-space line, (T, 6) with T >= 2 and every joint step <= max_step."""
    q_start, q_goal = np.asarray(q_start, np.float64), np.asarray(q_goal, np.float64)
    n = max(1, int(math.ceil(np.max(np.abs(q_goal - q_start)) / max_step)))
    s = np.linspace(0.0, 1.0, n + 1)[:, None]
    return (1 - s) * q_start + s * q_goal


def path_is_free(checker: CollisionChecker, qpos: np.ndarray, arm: str, path: np.ndarray) -> bool:
    """Whether ``arm`` following ``path`` (T, 6) touches nothing, with the rest of ``qpos`` (nq,) held."""
    return _first_collision(checker, np.asarray(qpos, np.float64), checker.scene.arm_qpos_adr[arm],
                            np.asarray(path, np.float64))[0] < 0


def _first_collision(checker: CollisionChecker, qpos: np.ndarray, adr: np.ndarray, path: np.ndarray):
    q = qpos.copy()
    for i, qa in enumerate(path):
        q[adr] = qa
        c = checker.contacts(q)
        if c:
            return i, tuple((a, b) for a, b, _ in c)
    return -1, ()


def plan_path(checker: CollisionChecker, qpos_start: np.ndarray, arm: str, q_goal: np.ndarray,
              config: MotionConfig | None = None) -> MotionPlan:
    """Plan ``arm`` from the configuration ``qpos_start`` (nq,) to joints ``q_goal`` (6,).

    Everything else in ``qpos_start`` (the other arm, objects) is held fixed during the check.
    """
    config = config or checker.config
    scene = checker.scene
    if arm not in aloha.ARMS:
        raise ValueError(f"arm must be one of {aloha.ARMS}, got {arm!r}")
    qpos_start = np.asarray(qpos_start, np.float64)
    if qpos_start.shape != (scene.model.nq,):
        raise ValueError(f"qpos_start must have shape ({scene.model.nq},), got {qpos_start.shape}")
    q_goal = np.asarray(q_goal, np.float64)
    if q_goal.shape != (6,) or not np.all(np.isfinite(q_goal)):
        raise ValueError(f"q_goal must be 6 finite joint angles, got shape {q_goal.shape}")
    lim = aloha.JOINT_LIMITS
    if np.any(q_goal < lim[:, 0] - 1e-6) or np.any(q_goal > lim[:, 1] + 1e-6):
        return MotionPlan(arm, q_goal[None], False, 0, (("joint_limits", arm),))
    adr = scene.arm_qpos_adr[arm]
    q0 = qpos_start[adr]
    direct = interpolate(q0, q_goal, config.max_joint_step)
    idx, pairs = _first_collision(checker, qpos_start, adr, direct)
    if idx < 0:
        return MotionPlan(arm, direct, True, -1, ())
    if config.via_home:
        via = np.concatenate([interpolate(q0, aloha.HOME_JOINTS, config.max_joint_step),
                              interpolate(aloha.HOME_JOINTS, q_goal, config.max_joint_step)[1:]])
        if _first_collision(checker, qpos_start, adr, via)[0] < 0:
            return MotionPlan(arm, via, True, idx, pairs)
    if config.via_lift > 0:
        lift = lambda q: np.clip(q - np.array([0.0, config.via_lift, 0, 0, 0, 0]), lim[:, 0], lim[:, 1])  # noqa: E731
        pts = [q0, lift(q0), lift(q_goal), q_goal]
        via = np.concatenate([interpolate(a, b, config.max_joint_step)[1 if i else 0:]
                              for i, (a, b) in enumerate(zip(pts[:-1], pts[1:]))])
        if _first_collision(checker, qpos_start, adr, via)[0] < 0:
            return MotionPlan(arm, via, True, idx, pairs)
    # a blocked start (idx 0) or goal has no free path: no search then
    if config.rrt_iters > 0 and idx > 0 and _first_collision(checker, qpos_start, adr, q_goal[None])[0] < 0:
        path = _rrt_connect(checker, qpos_start, adr, q0, q_goal, config)
        if path is not None:
            return MotionPlan(arm, path, True, idx, pairs)
    return MotionPlan(arm, direct, False, idx, pairs)


def _rrt_connect(checker: CollisionChecker, qpos: np.ndarray, adr: np.ndarray, q_start: np.ndarray,
                 q_goal: np.ndarray, config: MotionConfig) -> np.ndarray | None:
    """RRT-Connect (Kuffner & LaValle 2000) for one arm between two free configurations: a tree grows from
    each end; each iteration extends one toward a random sample, then grows the other greedily toward the new
    node.  The first joined path is shortcut and resampled at ``max_joint_step``.  Returns (T, 6) or None.

    Seeded by the problem itself, so the same start and goal give the same path (no global RNG).
    """
    lim = aloha.JOINT_LIMITS
    lo = np.maximum(np.minimum(q_start, q_goal) - config.rrt_margin, lim[:, 0])
    hi = np.minimum(np.maximum(q_start, q_goal) + config.rrt_margin, lim[:, 1])
    rng = np.random.default_rng(zlib.crc32(np.concatenate([q_start, q_goal]).tobytes()))

    def free(a, b):  # a is known to be free
        return _first_collision(checker, qpos, adr, interpolate(a, b, config.max_joint_step)[1:])[0] < 0

    def extend(tree, target):  # index of the new node, or None when the step collides
        nodes, parents = tree
        i = int(np.argmin(np.abs(np.asarray(nodes) - target).max(axis=1)))
        step = target - nodes[i]
        n = np.abs(step).max()
        q = target if n <= config.rrt_step else nodes[i] + step * (config.rrt_step / n)
        if not free(nodes[i], q):
            return None
        nodes.append(q)
        parents.append(i)
        return len(nodes) - 1

    def branch(tree, i):  # root .. node i
        nodes, parents = tree
        out = []
        while i >= 0:
            out.append(nodes[i])
            i = parents[i]
        return out[::-1]

    start_tree, goal_tree = ([q_start], [-1]), ([q_goal], [-1])
    a, b = start_tree, goal_tree
    for _ in range(config.rrt_iters):
        ia = extend(a, rng.uniform(lo, hi))
        if ia is not None:
            target = a[0][ia]
            while (ib := extend(b, target)) is not None:
                if np.abs(b[0][ib] - target).max() < 1e-12:  # the trees meet
                    if a is start_tree:
                        way = branch(a, ia) + branch(b, ib)[::-1][1:]
                    else:
                        way = branch(b, ib) + branch(a, ia)[::-1][1:]
                    return _densify(_shortcut(way, free, rng), config.max_joint_step)
        a, b = b, a
    return None


def _shortcut(way: list, free, rng, tries: int = 40) -> list:
    """Random shortcutting: join two waypoints directly where the line between them is free."""
    for _ in range(tries):
        if len(way) < 3:
            break
        i, j = sorted(int(k) for k in rng.choice(len(way), 2, replace=False))
        if j - i > 1 and free(way[i], way[j]):
            way = way[:i + 1] + way[j:]
    return way


def _densify(way: list, max_step: float) -> np.ndarray:
    """Waypoints joined by straight lines with every joint step <= max_step, (T, 6)."""
    return np.concatenate([interpolate(p, q, max_step)[1 if k else 0:]
                           for k, (p, q) in enumerate(zip(way[:-1], way[1:]))])


def execute_path(env, state, plan: MotionPlan, *, gripper: float | None = None, settle_steps: int = 10,
                 max_joint_speed: float | None = None):
    """Drive ``plan.arm`` along ``plan.path`` with position targets on ``env`` (an ``AlohaEnv``).

    The path is retimed so no joint target moves faster than ``max_joint_speed`` (rad/s, default
    MotionConfig's), then held for ``settle_steps`` control steps.  The other arm keeps its targets; the
    gripper keeps its command unless ``gripper`` (0..1) is given.  Every environment of the batch follows
    the same path.  Returns (final State, qpos trajectory (T, B, nq)).
    """
    if not plan.valid:
        raise ValueError("plan must be valid (plan.valid is False); refusing to drive into a collision")
    speed = max_joint_speed or MotionConfig().max_joint_speed
    dt = env.scene.config.timestep * env.scene.config.n_substeps
    path = plan.path
    dist = np.concatenate([[0.0], np.cumsum(np.max(np.abs(np.diff(path, axis=0)), axis=1))])
    n = max(1, int(math.ceil(dist[-1] / (speed * dt))))
    s = np.linspace(0.0, dist[-1], n + 1)[1:]
    targets = np.stack([np.interp(s, dist, path[:, j]) for j in range(6)], axis=1) if dist[-1] > 0 else path[-1:]
    base = np.asarray(env.ctrl_to_action(np.asarray(state.ctrl)), np.float64)
    off = 7 * aloha.ARMS.index(plan.arm)
    if gripper is not None:
        base[:, off + 6] = float(gripper)
    traj = []
    for q in list(targets) + [targets[-1]] * settle_steps:
        a = base.copy()
        a[:, off:off + 6] = q
        state = env.step(state, a)
        traj.append(np.asarray(state.qpos))
    return state, np.stack(traj)
