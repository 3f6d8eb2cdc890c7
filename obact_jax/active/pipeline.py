"""The whole active-vision loop (§III-B and §III-C) on the simulated ALOHA: ``plan_view`` runs

    1 exploration (six views, both arms)          5 candidates (hemisphere, IK-feasible set V of eq. 1)
    2 role assignment (observer / actor)          6 initialisation (render all, match-score, best k;
    3 sparse-view 3DGS from the observer's views    then register the best to the demo, see below)
    4 object centre (box of object Gaussians)     7 refinement (eq. 7 on SE(3), k starts in parallel)
                                                  8 move the observer there and capture the real view

and returns a ``ViewPlan`` composed of each stage's frozen record (``Reconstruction``, ``Initialisation``,
``Refinement``, ``Reached``; the held-out metrics ``heldout.HeldoutMetrics``) and each stage's wall time (the
paper's Table III).  Each stage is a function of its own (``reconstruct``, ``object_centre``,
``feasible_candidates``, ``initialise``, ``refine_stage``, ``move_observer``) that a caller can run alone.

Beyond the paper, stage 6 ends with a registration (``active.register``): the matches of the best
candidates' renders with the demonstration, lifted by rendered and demo depth, give the rigid jump to
the view that sees the object as the demonstration did.  The candidate grid is 30 deg / 12 deg / 10 cm
coarse, and eq. 7 re-centres the object mask, so it cannot correct where the camera points: the best
candidate looks at the object centre while v*_demo looks at the key part (13-21 deg apart on Pick Mug).
A registered view replaces the best candidate only if it is feasible and match-scores at least as well.

Image windows.  The D405-like wrist camera sees the whole workspace (87 deg); a task object covers about
50 x 60 of 320 x 240 pixels.  Reconstruction, candidate renders and eq. 7 therefore work on fixed-size
windows of the full-resolution image (``PipelineConfig.window``; ``active.images.Window``, whose camera is the
same pinhole with a shifted principal point): per exploration view a window around the
object's segmentation centroid, and for virtual views the centre window (every candidate looks at the
object centre), which also keeps the lower image where the gripper appears, so eq. 7's gripper term acts.
The demonstration image is used through a window of the same size around its object.

Frames.  Everything is in the robot (world) frame as the robot believes it (reported poses with
calibration noise).  The reconstruction uses the observer poses corrected by ICP (``reconstruct``), and
the fit's rigid alignment to the reported poses (``FitResult.T_robot_recon``, ``splat.fit.
align_scene_to_robot``) maps between the reconstruction frame and the robot frame.
"""

from __future__ import annotations

import contextlib
import dataclasses
import time
import warnings
from typing import Callable

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from obact_jax._repr import added, stable_repr
from obact_jax.geometry import host
from obact_jax import robot
from obact_jax.active.candidates import CandidateConfig, Candidates, filter_feasible, hemisphere_candidates
from obact_jax.active.explore import Exploration, explore
from obact_jax.active.heldout import HeldoutMetrics, heldout_metrics
from obact_jax.active.images import Window, static_mask
from obact_jax.active.refine import RefineConfig, RefineResult, refine_views
from obact_jax.active.register import Registration, register_to_demo
from obact_jax.active.roles import ROLE_METHODS, RoleAssignment, exploration_roles
from obact_jax.active.score import CandidateScores, score_candidates
from obact_jax.geometry import SE3, Camera, register_views
from obact_jax.sim import ik, motion, noise
from obact_jax.sim.render import SceneRenderer, gripper_mask
from obact_jax.sim.tasks.base import CAMERA_POS_TOL, CAMERA_ROT_TOL_DEG, VIEWS_PER_ARM, Task, TaskScene
from obact_jax import splat
from obact_jax.splat import RenderConfig, RenderOverflowWarning
from obact_jax.splat.fit import FitConfig, FitResult, fit_gaussians
from obact_jax.vision import Matcher, SiftMatcher, match_scores

MIN_EXPLORATION_VIEWS, MAX_EXPLORATION_VIEWS = 2, 6  # per arm
MIN_ALIGN_VIEWS = 3  # frame alignment needs three views (the paper, section IV-C)
STAGES = ("exploration", "roles", "reconstruction", "centre", "candidates", "initialisation", "refinement", "move")
# The paper's Table III (RTX 4080, seconds): InstantSplat init 20 + 3DGS training 23, view init 3,
# differentiable rendering 12.
PAPER_TABLE_III = {"reconstruction": 43.0, "initialisation": 3.0, "refinement": 12.0}


@dataclasses.dataclass(frozen=True)
class PipelineConfig:
    """Static settings of ``plan_view`` (hashable).  The measurements behind the defaults (roles, top_k,
    the fit's rates, start_from_location) are in ``benchmarks/measured/`` (``pipeline_*.json``, and
    ``2026-12-15/pipeline_config_choices.md`` for the ones once quoted here)."""

    window: tuple[int, int] = (112, 84)  # (width, height) of the image windows (see the module docstring)
    # stage 3, the sparse-view 3DGS: a short fit wants faster scale/colour/opacity rates than 3DGS's 30k-step
    # schedule.  18 steps (30 until 2026-12-18; ``benchmarks/measured/2026-12-18``, ``pipeline_steps*_12x2`` and
    # ``pipeline_t16s*_20x2``, ``pipeline_idle_s*``): the fit 0.5-0.65x as long, the compute 0.7-0.85x, for about
    # 0.15 dB of held-out PSNR and 1 cm more median reached-view error, the rates within their intervals
    fit: FitConfig = FitConfig(num_gaussians=4000, steps=18, lr_log_scales=0.03, lr_sh=0.03, lr_opacity=0.1,
                               scale_factor=0.7)
    candidates: CandidateConfig = CandidateConfig()  # stage 5: the hemisphere grid
    # stage 5: the IK that decides the feasible set V (with the believed calibration)
    candidate_ik: ik.IKConfig = ik.IKConfig(n_seeds=16, n_iters=60, pos_tol=CAMERA_POS_TOL,
                                            rot_tol_deg=CAMERA_ROT_TOL_DEG)
    # stage 7's starts: one, with small steps (multi-start selection by loss walked away from the demo view
    # with the descriptor-pyramid stand-in for DINOv2)
    top_k: int = 1
    # matches the 3DGS renders with the demonstration window: candidate scores, registration, registered-view
    # scores (any ``vision.Matcher``; hashable, e.g. a frozen dataclass)
    matcher: Matcher = SiftMatcher(max_features=500)
    # matches the real captures with the demonstration: the roles (stage 2) and where they locate v*_demo
    # (full images, hence the larger keypoint budget of ``SiftMatcher()``).  Plugging in one model for both:
    # ``dataclasses.replace(config, matcher=m, role_matcher=m)``
    role_matcher: Matcher = SiftMatcher()
    refine: RefineConfig = RefineConfig(steps=30, trans_scale=0.002, rot_scale=0.005)  # stage 7 (eq. 7)
    render_batch: int = 24  # candidate renders per jitted call
    # the settings of every render of the plan; ``__post_init__`` writes it into ``fit.render`` and
    # ``refine.render``, so one value reaches the fit, scoring, registration, refinement and the held-out
    # metrics (whatever those two held before is replaced).  1024: the capacity every stage has rendered with.
    # (8-pixel tiles of 512 were 0.83x the compute alone but overflowed on about a third of 40 Pick Mug plans,
    # where 1024 at 16 px never did; ``benchmarks/measured/2026-12-18``, session 21)
    render: RenderConfig = RenderConfig(tile_capacity=1024)
    # how many of the best candidates are registered to the demonstration (``active.register``, beyond the
    # paper; 0 = off, the paper's initialisation)
    register_top: int = 3
    # "location" (``roles.exploration_roles``, beyond the paper: the arm nearer to where registering the
    # exploration RGB-D views to the demo puts v*_demo; the match score where no view registers) or "match"
    # (the paper's aggregated match score)
    roles: str = "location"
    register_views: bool = True  # correct the observer views' relative poses by ICP before the fit (``reconstruct``)
    # where the roles located the demonstration camera (``RoleAssignment.location``, from real RGB-D matches) and
    # the observer can reach it, refine from there instead of the best-scoring candidate (beyond the paper;
    # render match scores are a weak ranking with the SIFT stand-in)
    start_from_location: bool = False
    # leave the arms' pixels (segmentation) out of the reconstruction and of the held-out PSNR: the arms move
    # between captures (a static-scene fit lifted them as floaters)
    mask_arms: bool = True
    # test-time pose alignment of the held-out view before its PSNR (the protocol of pose-free sparse-view
    # evaluation, e.g. InstantSplat's: the actor's reported pose carries its own calibration error relative
    # to the observer's); 0 = at the reported pose only
    heldout_align_steps: int = 60
    # the world every collision check of the plan (candidate feasibility, the observer's move) and of the
    # exploration's moves runs in: "perceived" (``robot.world``: the robot's model at believed joints, the
    # table and the occupancy map of the exploration depth) or "truth" (the simulator's live state, for
    # diagnostics only: it reads the true object, occluder and distractor poses and the true joints)
    planner_world: str = "perceived"
    # stage 1: exploration views per arm (``explore(views_per_arm=)``; the paper's 3; the Fig. 5 ablation
    # runs 2 to 5).  The fit takes all of the observer's (at least three slots, see ``reconstruct``); with
    # fewer than ``MIN_ALIGN_VIEWS`` the views cannot be registered and aligned, and the fit stays at the
    # reported poses, as the paper does with two.  Added after the config's repr was stored in keys (view
    # cache, run.json): named in the repr only away from its default (``_repr``)
    exploration_views: int = added(VIEWS_PER_ARM)
    # compute the fit's held-out metrics (``ViewPlan.heldout``: an evaluation, after the reconstruction and
    # outside ``compute_seconds``; it changes nothing the plan decides).  Not in the repr, so not in any stored
    # key: plans with and without it are the same plan.  The grids leave it off (``evaluate.config.
    # grid_pipeline_config``: their records do not keep the PSNR, and it costs about a fifth of a fresh plan)
    heldout: bool = dataclasses.field(default=True, repr=False)
    __repr__ = stable_repr

    def __post_init__(self):
        if (isinstance(self.exploration_views, bool) or not isinstance(self.exploration_views, int)
                or not MIN_EXPLORATION_VIEWS <= self.exploration_views <= MAX_EXPLORATION_VIEWS):
            raise ValueError(f"exploration_views must be an int in [{MIN_EXPLORATION_VIEWS}, {MAX_EXPLORATION_VIEWS}], "
                             f"got {self.exploration_views!r}")
        w, h = self.window
        if not (isinstance(w, int) and isinstance(h, int) and w >= 16 and h >= 16):
            raise ValueError(f"window must be two ints >= 16, got {self.window}")
        if self.top_k < 1 or self.render_batch < 1 or self.register_top < 0:
            raise ValueError("top_k and render_batch must be >= 1 and register_top >= 0")
        for name in ("matcher", "role_matcher"):
            m = getattr(self, name)
            if not isinstance(m, Matcher):
                raise ValueError(f"{name} must be a vision.Matcher (callable), got {type(m).__name__}")
            try:
                hash(m)
            except TypeError:
                raise ValueError(f"{name} must be hashable (e.g. a frozen dataclass): PipelineConfig is a static "
                                 f"setting") from None
        if not isinstance(self.heldout, bool):
            raise ValueError(f"heldout must be a bool, got {self.heldout!r}")
        if not isinstance(self.heldout_align_steps, int) or self.heldout_align_steps < 0:
            raise ValueError(f"heldout_align_steps must be an int >= 0, got {self.heldout_align_steps!r}")
        if self.planner_world not in robot.PLANNER_WORLDS:
            raise ValueError(f"planner_world must be one of {robot.PLANNER_WORLDS}, got {self.planner_world!r}")
        if self.roles not in ROLE_METHODS:
            raise ValueError(f"roles must be one of {ROLE_METHODS}, got {self.roles!r}")
        if not isinstance(self.render, RenderConfig):
            raise ValueError(f"render must be a splat.RenderConfig, got {type(self.render).__name__}")
        # one render setting: pushed down rather than checked for agreement, so PipelineConfig(render=...)
        # and dataclasses.replace(config, render=...) need no matching edits of fit and refine
        object.__setattr__(self, "fit", dataclasses.replace(self.fit, render=self.render))
        object.__setattr__(self, "refine", dataclasses.replace(self.refine, render=self.render))

    @property
    def aligns_views(self) -> bool:
        """Whether the observer's views are registered and the fit aligned to the reported poses (enough
        views for it, and ``register_views``)."""
        return self.register_views and self.exploration_views >= MIN_ALIGN_VIEWS

    @staticmethod
    def fast() -> "PipelineConfig":
        """A cheap preset for tests and quick looks: fewer Gaussians, steps and candidates."""
        base = PipelineConfig()
        return dataclasses.replace(
            base, window=(96, 72), fit=dataclasses.replace(base.fit, num_gaussians=2500, steps=15),
            candidates=CandidateConfig(radii=(0.28, 0.36), elevations_deg=(25.0, 40.0, 55.0),
                                       azimuths_deg=tuple(float(a) for a in range(0, 360, 30))),
            refine=dataclasses.replace(base.refine, steps=12))


# ---------------------------------------------------------------------------------------------- stage records
@dataclasses.dataclass(frozen=True, eq=False)
class Reconstruction:
    """Stage 3: the sparse-view 3DGS of the observer's exploration views."""

    fit: FitResult  # the fit (its T_robot_recon maps the reconstruction frame to the robot frame)
    views: tuple[int, ...]  # exploration indices of its views, in order (a repeated one stands in for a missing view)


@dataclasses.dataclass(frozen=True, eq=False)
class DemoWindow:
    """The window of the demonstration capture around its object (eq. 7's and the matcher's target)."""

    rgb: np.ndarray  # (h, w, 3) float32 in [0, 1]
    depth: np.ndarray  # (h, w) metres
    mask: np.ndarray  # (h, w) bool, the object
    camera: Camera  # the window's camera


@dataclasses.dataclass(frozen=True, eq=False)
class Initialisation:
    """Stage 6: the candidates rendered and match-scored, the best registered to the demo, the starts of eq. 7."""

    work_camera: Camera  # the centre window of the capture camera: every virtual view's camera
    demo: DemoWindow  # the demonstration window
    grip_mask: np.ndarray  # (h, w) float, the observer's gripper in the work camera (eq. 7's IoU term)
    scores: CandidateScores  # match score of every candidate (invalid: nothing could be scored)
    registration: Registration | None  # the best ``register_top`` candidates registered to the demo (None: off)
    # (K, 4, 4) robot frame: the refinement's starts, best first (K = top_k; (0, 4, 4) when scores are invalid)
    starts: np.ndarray
    init_source: str  # where starts[0] came from: 'candidate<i>', 'registered<i>' or 'located' ('' if none)
    num_overflow: int  # the largest tile overflow of its renders (scoring, registration, registered views)

    @property
    def T_world_cam_init(self) -> np.ndarray | None:
        """(4, 4) the first start, or None when there is none."""
        return self.starts[0] if len(self.starts) else None


@dataclasses.dataclass(frozen=True, eq=False)
class Refinement:
    """Stage 7: eq. 7 from the starts (in the reconstruction frame; feasibility judged in the robot frame)."""

    result: RefineResult  # the multi-start refinement (its poses in the reconstruction frame)
    T_world_cam: np.ndarray  # (4, 4) the refined view, robot frame
    final_poses: np.ndarray  # (K, 4, 4) each start's kept iterate, robot frame
    # name -> (rgb (h, w, 3) in [0, 1], object mask (h, w) bool) of the 3DGS at the "initial" and "refined" views
    renders: dict
    num_overflow: int  # the largest tile overflow of the refinement and of the two pictures


@dataclasses.dataclass(frozen=True, eq=False)
class Reached:
    """Stage 8: the view the observer was driven to (``data`` advanced) and the capture there."""

    T_world_cam_goal: np.ndarray  # (4, 4) the commanded view, robot frame
    # 'refined', 'refined-start<k>', 'registered<i>', 'located' or 'candidate<i>' (a fallback when the refined
    # view is unreachable)
    source: str
    observation: robot.Observation  # the capture at the reached view


@dataclasses.dataclass(frozen=True, eq=False)
class ViewPlan:
    """Everything ``plan_view`` computed (host arrays; poses (4, 4) robot frame, OpenCV cameras): one record
    per stage reached (None from the first stage not reached on)."""

    valid: bool  # a view was reached
    reason: str  # why not valid; '' when valid (or why the refinement was bypassed)
    exploration: Exploration  # stage 1
    roles: RoleAssignment  # stage 2 (after ``force_actor``)
    reconstruction: Reconstruction | None = None  # stage 3
    # the fit's held-out PSNR (an evaluation; None: no held-out view, or PipelineConfig.heldout off)
    heldout: HeldoutMetrics | None = None
    centre: np.ndarray | None = None  # stage 4: (3,) object centre
    candidates: Candidates | None = None  # stage 5
    initialisation: Initialisation | None = None  # stage 6
    refinement: Refinement | None = None  # stage 7
    move: Reached | None = None  # stage 8 (None: the observer was not moved)
    # stage -> wall seconds (first-call JIT compiles are inside the timings of the first plan in a process);
    # "heldout_eval" is the held-out metrics' (an evaluation, not in ``compute_seconds``)
    timings: dict = dataclasses.field(default_factory=dict)
    # stage -> the largest tile overflow of its renders (``Render.num_overflow``): "reconstruction",
    # "heldout", "initialisation" (scoring and registration), "refinement" (with the pictures); a stage that
    # rendered nothing is absent; non-zero means truncated renders (``plan_view`` warns, RenderOverflowWarning)
    render_overflow: dict = dataclasses.field(default_factory=dict)
    # which world the plan's collision checks ran in ('perceived' or 'truth', ``PipelineConfig.planner_world``)
    planner_world: str = "perceived"

    # the most read values, for short reads (each is one record's field)
    @property
    def observer(self) -> str:
        return self.roles.observer

    @property
    def actor(self) -> str:
        return self.roles.actor

    @property
    def fit(self) -> FitResult | None:
        return None if self.reconstruction is None else self.reconstruction.fit

    @property
    def refine(self) -> RefineResult | None:
        return None if self.refinement is None else self.refinement.result

    @property
    def reached(self) -> robot.Observation | None:
        return None if self.move is None else self.move.observation

    @property
    def goal_source(self) -> str:
        return "" if self.move is None else self.move.source

    @property
    def heldout_psnr(self) -> float:
        """dB after test-time pose alignment (nan: no held-out view, or not evaluated)."""
        return float("nan") if self.heldout is None else self.heldout.psnr

    @property
    def heldout_psnr_reported(self) -> float:
        """dB at the held-out view's reported pose (nan: no held-out view, or not evaluated)."""
        return float("nan") if self.heldout is None else self.heldout.psnr_reported

    @property
    def exploration_sim_s(self) -> float:
        """Simulated seconds of the exploration's motion."""
        return float(self.exploration.sim_seconds)

    @property
    def max_render_overflow(self) -> int:
        """The largest tile overflow of any render of the plan (0 = every render exact)."""
        return max(self.render_overflow.values(), default=0)

    @property
    def compute_seconds(self) -> float:
        """Wall time of stages 2-7 (the computation; exploration and moving are robot time)."""
        return float(sum(self.timings.get(k, 0.0) for k in STAGES[1:-1]))

    def best_exploration_view(self) -> int:
        """Index (0-5) of the observer's exploration view with the highest match score."""
        idx = self.exploration.of_arm(self.observer)
        s = np.asarray(self.roles.view_scores[self.observer])
        return idx[int(np.argmax(s))]


# ---------------------------------------------------------------------------------------------- helpers
def _stack_cameras(cams: list[Camera]) -> Camera:
    # stacked in NumPy: jnp.stack compiled a program per leaf and count on a cold run
    return jax.tree_util.tree_map(lambda *xs: jnp.asarray(np.stack([np.asarray(x, np.float32) for x in xs])), *cams)


def demo_window(demo: robot.Observation, size: tuple[int, int]) -> DemoWindow:
    """The window of ``size`` = (w, h) around the demo's object (matching is translation-invariant and eq. 7
    re-centres, so it need not be the centre one)."""
    win = Window.around_mask(demo.obj_mask, size)
    return DemoWindow(win.cut(demo.rgb).astype(np.float32) / 255.0, win.cut(demo.depth), win.cut(demo.obj_mask),
                      win.camera(demo.camera))


# jitted: eagerly, each frame change compiled a dozen single operations per batch size on a cold run
@jax.jit
def _recon_from_robot(T_robot_recon, T_robot_cam: SE3) -> SE3:
    return T_robot_recon.inverse().transform_pose(T_robot_cam)


@jax.jit
def _robot_from_recon(T_robot_recon, T_recon_cam: SE3) -> SE3:
    return T_robot_recon.transform_pose(T_recon_cam)


def _to_recon(fit: FitResult, T_robot_cam: np.ndarray) -> SE3:
    return _recon_from_robot(fit.T_robot_recon, host.to_se3(T_robot_cam))


def _to_robot(fit: FitResult, T_recon_cam: SE3) -> np.ndarray:
    return host.to_matrix(_robot_from_recon(fit.T_robot_recon, T_recon_cam))


def _render_view(fit: FitResult, camera: Camera, T_robot_cam: np.ndarray, render: RenderConfig):
    """(rgb (H, W, 3) in [0, 1], object mask (H, W) bool, tile overflow int) of the fit at a robot-frame pose."""
    out = splat.render(fit.gaussians, camera, _to_recon(fit, T_robot_cam).inverse(), config=render)
    return np.clip(np.asarray(out.rgb), 0, 1), np.asarray(out.features[..., 0]) > 0.5, int(out.num_overflow)


def _record_overflow(render_overflow: dict, stage: str, value: int, config: PipelineConfig) -> None:
    """File a stage's largest tile overflow in ``render_overflow`` and warn when it is non-zero."""
    render_overflow[stage] = int(value)
    if value > 0:
        warnings.warn(f"plan_view: the {stage} renders dropped {int(value)} Gaussian-tile pairs (tiles full at "
                      f"tile_capacity={config.render.tile_capacity}); raise PipelineConfig.render.tile_capacity",
                      RenderOverflowWarning, stacklevel=3)


def _feasible_fn(calib, arm, checker, data, config: PipelineConfig):
    """T_world_cam SE3 (B,) -> (B,) bool: believed-IK reachable and collision-free for ``arm`` in ``checker``'s
    world (``robot.world.PerceivedChecker``: the commanded readings against the robot's model and the map,
    the other arm at its encoder readings; the truth checker: the physics' joints in ``data.qpos``)."""
    adr = checker.scene.arm_qpos_adr[arm]

    def fn(T: SE3):
        M = host.to_matrix(T)
        # any batch size: the IK pads its rows to two buckets itself (sim.ik.ROW_BUCKETS)
        q, ok, _, _ = robot.camera_ik(calib, arm, M, config=config.candidate_ik)
        qj = robot.planning_joints(checker, arm, robot.true_joints(calib, arm, q))
        out = np.zeros(len(M), bool)
        qpos = robot.planning_qpos(checker, data)
        for i in np.nonzero(ok)[0]:
            qpos[adr] = qj[i]
            out[i] = not checker.in_collision(qpos)
        return out

    return fn


def planner(ts: TaskScene, calib: noise.Calibration, exploration: Exploration, world: str,
            checker: motion.CollisionChecker | None = None):
    """The checker every plan after the exploration uses: in the perceived world, the robot's model with the
    occupancy map of all six exploration views (``exploration.occupancy``); in 'truth', ``checker`` (the
    simulator's state; default a new one).  The motion settings are ``checker``'s where given."""
    if world not in robot.PLANNER_WORLDS:
        raise ValueError(f"world must be one of {robot.PLANNER_WORLDS}, got {world!r}")
    checker = motion.CollisionChecker(ts.scene) if checker is None else checker
    if world == "truth":
        return checker
    if exploration.occupancy is None:
        raise ValueError("exploration has no occupancy map (a hand-made record): the perceived world needs one")
    return robot.PerceivedChecker(ts.scene, calib, exploration.occupancy, checker.config)


# ---------------------------------------------------------------------------------------------- stages
def choose_roles(key, demo: robot.Observation, exploration: Exploration, config: PipelineConfig,
                 roles: RoleAssignment | None = None, force_actor: str | None = None) -> RoleAssignment:
    """Stage 2: observer and actor (``exploration_roles`` with ``config.role_matcher``; ``roles`` when given);
    ``force_actor`` fixes the actor (the two swap when the roles chose the other arm)."""
    if roles is None:
        roles = exploration_roles(key, demo, exploration, method=config.roles, matcher=config.role_matcher)
    if force_actor is not None and roles.actor != force_actor:
        roles = dataclasses.replace(roles, actor=force_actor, observer=roles.actor)
    return roles


def observer_views(exploration: Exploration, roles: RoleAssignment) -> list[int]:
    """The observer's exploration indices that were reached and saw the object."""
    return [i for i in exploration.of_arm(roles.observer)
            if exploration.reached[i] and exploration.views[i].obj_mask.any()]


def fit_observations(key, views: list, config: PipelineConfig) -> FitResult:
    """The sparse-view fit on object windows of ``views`` (robot.Observations, V >= 1); the object label
    (channel 0) comes from the segmentation; with ``config.mask_arms`` the arms' pixels are left out
    (``images.static_mask``).  With ``config.register_views`` the poses are first made consistent by ICP of
    the full frames (``geometry.register_views``) and the fit is aligned back to where the reported poses put
    the observed surface (``FitResult.T_robot_recon``)."""
    imgs, deps, labs, cams, masks = [], [], [], [], []
    for v in views:
        win = Window.around_mask(v.obj_mask, config.window)
        imgs.append(win.cut(v.rgb))
        deps.append(win.cut(v.depth))
        labs.append(win.cut(v.obj_mask).astype(np.float32)[..., None])
        cams.append(win.camera(v.camera))
        masks.append(win.cut(static_mask(v, config.mask_arms)))
    T = host.to_se3(np.stack([v.T_world_cam_reported for v in views]))
    distinct = len({id(v) for v in views})  # a repeated view stands in for a missing one
    # two exploration views per arm: no frame alignment, the fit at the reported poses (``aligns_views``)
    if not config.aligns_views or distinct < 2:
        return fit_gaussians(key, np.stack(imgs), np.stack(deps), T, _stack_cameras(cams), np.stack(labs), config.fit,
                             masks=np.stack(masks))
    # full frames: an object window alone (table and object) registers less reliably.  The arms stay in: ICP
    # trims them as outliers, and masking them moved exact poses by up to 5 mm (a different point sample)
    reg = register_views(key, np.stack([v.depth for v in views]), T, _stack_cameras([v.camera for v in views]))
    return fit_gaussians(key, np.stack(imgs), np.stack(deps), reg.T_world_cam, _stack_cameras(cams), np.stack(labs),
                         config.fit, T_world_cam_reported=T, masks=np.stack(masks))


def reconstruct(key, exploration: Exploration, roles: RoleAssignment, idx: list[int],
                config: PipelineConfig) -> Reconstruction:
    """Stage 3 from the observer's views ``idx`` (``observer_views``, non-empty): always three views (or
    ``config.exploration_views`` where more), so the fit compiles once per count (a missing view is replaced
    by the observer's best-scoring one, counted twice; the paper's setting always has three).  Blocks until
    the fit is done (so it can be timed)."""
    order = exploration.of_arm(roles.observer)
    scores = np.asarray(roles.view_scores[roles.observer])
    best_first = sorted(idx, key=lambda i: -float(scores[order.index(i)]))
    views = tuple(idx + [best_first[0]] * (max(MIN_ALIGN_VIEWS, config.exploration_views) - len(idx)))
    fit = fit_observations(key, [exploration.views[i] for i in views], config)
    jax.block_until_ready(fit.losses)
    return Reconstruction(fit, views)


def object_centre(fit: FitResult, min_opacity: float = 0.3):
    """Stage 4: centre (3,) of the axis-aligned box of the object-labelled, visible Gaussians (robot
    frame), and whether any exist."""
    g = fit.gaussians
    lab = np.asarray(g.features[:, 0]) > 0.5
    op = 1.0 / (1.0 + np.exp(-np.asarray(g.opacity_logits)))
    sel = lab & (op > min_opacity)
    if not sel.any():
        return np.zeros(3), False
    # every mean is moved, then selected: one shape (N, 3), where moving the selection compiled ~10 eager
    # primitives for every new count
    pts = np.asarray(fit.T_robot_recon.apply(jnp.asarray(g.means)), np.float64)[sel]
    return 0.5 * (pts.min(0) + pts.max(0)), True


def feasible_candidates(centre: np.ndarray, feasible, config: PipelineConfig) -> Candidates:
    """Stage 5: the hemisphere around ``centre`` (3,) with the feasible set V marked (``feasible``: the
    observer's T_world_cam SE3 (B,) -> (B,) bool)."""
    return filter_feasible(hemisphere_candidates(centre, config.candidates), feasible)


def initialise(key, fit: FitResult, cands: Candidates, centre: np.ndarray, demo: robot.Observation,
               roles: RoleAssignment, renderer: SceneRenderer, feasible, config: PipelineConfig,
               say: Callable[[str], None] = lambda msg: None) -> Initialisation:
    """Stage 6: render and match-score the feasible candidates in the centre window, register the best
    ``config.register_top`` to the demonstration (a registered view replaces the best candidate only where
    it is feasible and match-scores at least as well, the paper's criterion), and, with
    ``config.start_from_location``, start from the located demo camera where feasible.  ``feasible``: as
    in ``feasible_candidates``; ``key``: the registration's RANSAC."""
    work = Window.centred(demo.camera, config.window).camera(demo.camera)
    dw = demo_window(demo, config.window)
    grip = gripper_mask(renderer, roles.observer, intrinsics=work)
    say(f"rendering and scoring {cands.num_feasible} feasible candidates")
    cands_recon = dataclasses.replace(cands, T_world_cam=_to_recon(fit, host.to_matrix(cands.T_world_cam)))
    scores = score_candidates(fit.gaussians, work, cands_recon, dw.rgb, dw.mask, matcher=config.matcher,
                              batch_size=config.render_batch, render=config.render)
    overflow = int(scores.num_overflow)
    if not scores.valid:
        return Initialisation(work, dw, grip, scores, None, np.zeros((0, 4, 4)), "", overflow)
    top = scores.top_k(config.top_k)
    allc = host.to_matrix(cands.T_world_cam)
    starts = allc[top]
    source = f"candidate{int(top[0])}"
    reg = None
    if config.register_top > 0:
        # jump from the best candidates to the view their matches with the demo imply
        say(f"registering the best {config.register_top} candidates to the demonstration")
        top_r = scores.top_k(config.register_top)
        reg = register_to_demo(key, fit.gaussians, work, host.to_matrix(_to_recon(fit, allc[top_r])), dw.rgb,
                               dw.depth, dw.mask, dw.camera, config.matcher, render=config.render)
        overflow = max(overflow, int(reg.num_overflow))
        T_reg = _to_robot(fit, host.to_se3(reg.T_recon_cam))
        ok = np.nonzero(reg.valid)[0]
        if ok.size:
            ok = ok[np.asarray(feasible(host.to_se3(T_reg[ok])), bool)]
        if ok.size:
            # score each registered view on a window around its object, as the demo window is around the
            # demo's: a registered view need not centre the object, and the centre window would cut it
            rend = [_render_view(fit, Window.around_point(demo.camera, T_reg[i], centre, config.window)
                                 .camera(demo.camera), T_reg[i], config.render) for i in ok]
            overflow = max([overflow] + [r[2] for r in rend])
            s_reg = match_scores(config.matcher, dw.rgb, dw.mask, [r[0] for r in rend], [r[1] for r in rend])
            j = int(np.argmax(s_reg))
            if s_reg[j] >= scores.scores[top[0]]:
                starts = np.concatenate([T_reg[ok[j]][None], starts[:-1]])
                source = f"registered{int(top_r[ok[j]])}"
    loc = roles.location
    if config.start_from_location and loc is not None and loc.valid:
        T_loc = np.asarray(loc.T_world_cam, np.float64)
        if bool(np.asarray(feasible(host.to_se3(T_loc[None])), bool)[0]):
            starts = np.concatenate([T_loc[None], starts[:-1]])
            source = "located"
    return Initialisation(work, dw, grip, scores, reg, starts, source, overflow)


def refine_stage(fit: FitResult, init: Initialisation, feasible, config: PipelineConfig) -> Refinement:
    """Stage 7: eq. 7 from ``init.starts`` in the reconstruction frame (feasibility judged in the robot frame
    by ``feasible``), and the 3DGS pictures at the initial and refined views."""
    def feasible_recon(T_recon: SE3):
        return feasible(_robot_from_recon(fit.T_robot_recon, T_recon))

    ref = refine_views(fit.gaussians, init.work_camera, _to_recon(fit, init.starts), init.demo.rgb, init.demo.mask,
                       init.grip_mask, config=config.refine, feasible_fn=feasible_recon)
    T_ref = _to_robot(fit, ref.pose)
    pictures = {"initial": _render_view(fit, init.work_camera, init.T_world_cam_init, config.render),
                "refined": _render_view(fit, init.work_camera, T_ref, config.render)}
    return Refinement(ref, T_ref, _to_robot(fit, ref.final_poses), {k: p[:2] for k, p in pictures.items()},
                      max([int(ref.num_overflow)] + [p[2] for p in pictures.values()]))


def goal_views(init: Initialisation, refinement: Refinement, cands: Candidates) -> list[tuple[str, np.ndarray]]:
    """Stage 8's goals in order: the refined view, else the other refined starts, else a registered or
    located start, else the 8 best-scoring candidates.  Returns [(source, T_world_cam (4, 4))]."""
    ref = refinement.result
    goals = [("refined", refinement.T_world_cam)] if ref.valid else []
    for k in np.argsort(ref.final_losses):
        if int(k) != ref.start:
            goals.append((f"refined-start{int(k)}", refinement.final_poses[int(k)]))
    if init.init_source.startswith("registered") or init.init_source == "located":
        goals.append((init.init_source, init.T_world_cam_init))
    allc = host.to_matrix(cands.T_world_cam)
    return goals + [(f"candidate{int(i)}", allc[int(i)]) for i in init.scores.top_k(8)]


def move_observer(task: Task, ts: TaskScene, data: mujoco.MjData, calib: noise.Calibration, observer: str,
                  goals: list, renderer: SceneRenderer, checker: motion.CollisionChecker, camera: Camera,
                  seed: int = 0, on_step=None) -> Reached | None:
    """Stage 8: drive ``observer`` to the first of ``goals`` ([(source, T_world_cam (4, 4))]) with a
    collision-free path in ``checker``'s world (``planner``; ``data`` advanced) and capture there with
    ``camera``; None if none is reachable.  on_step: ``robot.drive``'s."""
    # the IK starts at the encoder readings (the joints as the robot knows them)
    q_now = np.asarray(noise.measured_joints(calib, observer, data.qpos[ts.scene.arm_qpos_adr[observer]]), np.float64)
    for source, T_goal in goals:
        # the IK branch nearest the current joints first (short, usually free path), then the best of many
        # seeds (another branch may have a free path when the near one has none)
        plan = None
        for local in (True, False):
            q_cmd, ok, _, _ = robot.camera_ik(calib, observer, T_goal[None], seed=seed, q_init=q_now[None],
                                              local=local)
            if not ok[0]:
                continue
            p = robot.plan_moves(checker, data, {observer: robot.true_joints(calib, observer, q_cmd[0])})[observer]
            if p.valid:
                plan = p
                break
        if plan is None:
            continue
        robot.drive(task, ts, data, {observer: plan.path}, on_step=on_step)
        return Reached(T_goal, source, robot.capture(renderer, task, ts, data, calib, observer, camera))
    return None


@contextlib.contextmanager
def _timed(timings: dict, name: str):
    """Files the block's wall seconds in ``timings[name]``."""
    t0 = time.perf_counter()
    yield
    timings[name] = time.perf_counter() - t0


def plan_view(task: Task, ts: TaskScene, data: mujoco.MjData, calib: noise.Calibration, demo: robot.Observation, *,
              exploration: Exploration | None = None, roles: RoleAssignment | None = None,
              force_actor: str | None = None, config: PipelineConfig = PipelineConfig(),
              renderer: SceneRenderer | None = None, checker: motion.CollisionChecker | None = None, seed: int = 0,
              progress: Callable[[str], None] | None = None,
              on_step: Callable[[mujoco.MjData], None] | None = None) -> ViewPlan:
    """Stages 1-8 for the current scene in ``data`` (advanced in place by the robot's motions).

    demo: the demonstration capture at v*_demo (its rgb, obj_mask and camera are used);
    exploration / roles: reuse stages 1-2 when given; force_actor: fix the actor (tasks whose tool is
    already in one gripper); progress: called with a short message as each stage starts; on_step: called
    with ``data`` after every control step of the robot's moves (exploration and stage 8; e.g. to film them,
    ``sim.video.StateTrace``; it must not change the physics).
    Degenerate cases (nothing seen, no matches, no feasible candidate, unreachable goal) give
    ``valid=False`` with a reason; nothing raises for them and no pose is NaN.
    """
    say = progress or (lambda msg: None)
    renderer = SceneRenderer(ts.scene) if renderer is None else renderer
    checker = motion.CollisionChecker(ts.scene) if checker is None else checker  # truth, and the motion settings
    timings, overflow = {}, {}
    key = jax.random.PRNGKey(seed)
    with _timed(timings, "exploration"):
        if exploration is None:
            say("exploring: six views, two at a time")
            exploration = explore(task, ts, data, calib, demo.camera, renderer=renderer, checker=checker, seed=seed,
                                  planner_world=config.planner_world, on_step=on_step,
                                  views_per_arm=config.exploration_views,
                                  held_tool=robot.task_held_tool(task, ts, force_actor))
    say("assigning observer and actor")
    with _timed(timings, "roles"):
        roles = choose_roles(jax.random.fold_in(key, 2), demo, exploration, config, roles, force_actor)
    plan = ViewPlan(False, "", exploration, roles, timings=timings, render_overflow=overflow,
                    planner_world=config.planner_world)
    idx = observer_views(exploration, roles)
    if not idx:
        return dataclasses.replace(plan, reason="the observer saw the object in none of its exploration views")
    say(f"reconstructing from {len(idx)} observer views")
    with _timed(timings, "reconstruction"):
        rec = reconstruct(key, exploration, roles, idx, config)
    _record_overflow(overflow, "reconstruction", rec.fit.num_overflow, config)
    plan = dataclasses.replace(plan, reconstruction=rec)
    fit = rec.fit
    if not bool(fit.valid):
        return dataclasses.replace(plan, reason="the reconstruction failed (non-finite loss or ill-posed alignment)")
    held = None
    if config.heldout:
        with _timed(timings, "heldout_eval"):  # an evaluation, not a stage: not in compute_seconds
            held = heldout_metrics(fit, exploration, idx, roles.actor, config)
    if held is not None:
        _record_overflow(overflow, "heldout", held.num_overflow, config)
    with _timed(timings, "centre"):
        centre, ok = object_centre(fit)
    plan = dataclasses.replace(plan, heldout=held, centre=centre)
    if not ok:
        return dataclasses.replace(plan, reason="no object Gaussians in the reconstruction (empty object mask)")
    say("sampling candidate views and checking reachability")
    with _timed(timings, "candidates"):
        world = planner(ts, calib, exploration, config.planner_world, checker)
        feasible = _feasible_fn(calib, roles.observer, world, data, config)
        cands = feasible_candidates(centre, feasible, config)
    plan = dataclasses.replace(plan, candidates=cands)
    if cands.num_feasible == 0:
        return dataclasses.replace(plan, reason="no feasible candidate view")
    with _timed(timings, "initialisation"):
        init = initialise(jax.random.fold_in(key, 1), fit, cands, centre, demo, roles, renderer, feasible, config, say)
    _record_overflow(overflow, "initialisation", init.num_overflow, config)
    plan = dataclasses.replace(plan, initialisation=init)
    if not init.scores.valid:
        return dataclasses.replace(plan, reason=init.scores.reason)
    say(f"refining the best {len(init.starts)} views by gradient descent (eq. 7)")
    with _timed(timings, "refinement"):
        refinement = refine_stage(fit, init, feasible, config)
    _record_overflow(overflow, "refinement", refinement.num_overflow, config)
    plan = dataclasses.replace(plan, refinement=refinement)
    say("moving the observer")
    with _timed(timings, "move"):
        reached = move_observer(task, ts, data, calib, roles.observer, goal_views(init, refinement, cands), renderer,
                                world, demo.camera, seed, on_step)
    plan = dataclasses.replace(plan, move=reached)
    if reached is None:
        return dataclasses.replace(plan, reason="no refined or candidate view could be reached without collision")
    # valid = a view was reached; a fallback from an invalid refinement says so in the reason
    ref = refinement.result
    reason = "" if ref.valid else f"refinement invalid ({ref.reason}); moved to {reached.source}"
    return dataclasses.replace(plan, valid=True, reason=reason)
