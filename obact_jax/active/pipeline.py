"""The whole active-vision loop (§III-B and §III-C) on the simulated ALOHA: ``plan_view`` runs

    1 exploration (six views, both arms)          5 candidates (hemisphere, IK-feasible set V of eq. 1)
    2 role assignment (observer / actor)          6 initialisation (render all, match-score, best k;
    3 sparse-view 3DGS from the observer's views    then register the best to the demo, see below)
    4 object centre (box of object Gaussians)     7 refinement (eq. 7 on SE(3), k starts in parallel)
                                                  8 move the observer there and capture the real view

and returns a ``ViewPlan`` holding every intermediate and each stage's wall time (the paper's Table III).

Beyond the paper, stage 6 ends with a registration (``active.register``): the matches of the best
candidates' renders with the demonstration, lifted by rendered and demo depth, give the rigid jump to
the view that sees the object as the demonstration did.  The candidate grid is 30 deg / 12 deg / 10 cm
coarse, and eq. 7 re-centres the object mask, so it cannot correct where the camera points: the best
candidate looks at the object centre while v*_demo looks at the key part (13-21 deg apart on Pick Mug).
A registered view replaces the best candidate only if it is feasible and match-scores at least as well.

Image windows.  The D405-like wrist camera sees the whole workspace (87 deg); a task object covers about
50 x 60 of 320 x 240 pixels.  Reconstruction, candidate renders and eq. 7 therefore work on fixed-size
windows of the full-resolution image (``PipelineConfig.window``; the camera of a window is the same
pinhole with a shifted principal point, ``Camera.crop``): per exploration view a window around the
object's segmentation centroid, and for virtual views the centre window (every candidate looks at the
object centre), which also keeps the lower image where the gripper appears, so eq. 7's gripper term acts.
The demonstration image is used through a window of the same size around its object.

Frames.  Everything is in the robot (world) frame as the robot believes it (reported poses with
calibration noise).  The reconstruction uses the observer poses corrected by ICP (``reconstruct``), and
the fit's rigid alignment to the reported poses (``FitResult.T_robot_recon``, ``splat.fit.
align_scene_to_robot``) maps between the reconstruction frame and the robot frame.
"""

from __future__ import annotations

import dataclasses
import time
import warnings
from typing import Callable

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from obact_jax.geometry import host
from obact_jax import robot
from obact_jax.active.candidates import CandidateConfig, Candidates, filter_feasible, hemisphere_candidates
from obact_jax.active.explore import Exploration, explore
from obact_jax.active.refine import RefineConfig, RefineResult, refine_views
from obact_jax.active.register import Registration, register_to_demo
from obact_jax.active.roles import ROLE_METHODS, RoleAssignment, exploration_roles
from obact_jax.active.score import CandidateScores, score_candidates
from obact_jax.geometry import SE3, Camera, register_views
from obact_jax.sim import aloha, ik, motion, noise
from obact_jax.sim.render import SceneRenderer, gripper_mask
from obact_jax.sim.tasks.base import CAMERA_POS_TOL, CAMERA_ROT_TOL_DEG, Task, TaskScene
from obact_jax import splat
from obact_jax.splat import RenderConfig, RenderOverflowWarning
from obact_jax.splat.fit import (FitConfig, FitResult, align_heldout_pose, fit_gaussians, heldout_psnr,
                                 render_in_robot_frame)
from obact_jax.vision import SiftMatcher, match_scores

STAGES = ("exploration", "roles", "reconstruction", "centre", "candidates", "initialisation", "refinement", "move")
# The paper's Table III (RTX 4080, seconds): InstantSplat init 20 + 3DGS training 23, view init 3,
# differentiable rendering 12.
PAPER_TABLE_III = {"reconstruction": 43.0, "initialisation": 3.0, "refinement": 12.0}


@dataclasses.dataclass(frozen=True)
class PipelineConfig:
    """Static settings of ``plan_view`` (hashable).

    window: (width, height) of the image windows (see the module docstring); fit / refine: the
    reconstruction and eq.-7 settings; candidates: the hemisphere grid; candidate_ik: IK used for the
    feasible set (believed calibration); top_k: refinement starts; max_features: SIFT keypoints per image
    when scoring candidates; render_batch: candidate renders per jitted call; register_top: how many of
    the best candidates are registered to the demonstration (``active.register``, beyond the paper;
    0 = off, the paper's initialisation); roles: "location" (default, ``roles.exploration_roles``, beyond
    the paper: the arm nearer to where registering the exploration RGB-D views to the demo puts v*_demo;
    the match score where no view registers) or "match" (the paper's aggregated match score).  Measured on
    20 Pick Mug scenes (10 occluded): the nearer arm became the observer in 18 with "location", 15 with
    "match" (occluders hide the nearer arm's demo-like views, so its match score drops).
    register_views: correct the observer views' relative poses by ICP before the fit (``reconstruct``).
    start_from_location: where the roles located the demonstration camera (``RoleAssignment.location``,
    from real RGB-D matches) and the observer can reach it, refine from there instead of the best-scoring
    candidate (beyond the paper).  Render match scores are a weak ranking with the SIFT stand-in: in one
    Insert Coin scene the best candidate was 15 cm / 58 deg from v*_demo with score 2.0, and the candidate
    nearest to it (5 cm / 5 deg) ranked 51st with 0.6.
    mask_arms: leave the arms' pixels (segmentation) out of the reconstruction and of the held-out PSNR:
    the arms move between captures (a static-scene fit lifted them as floaters, and the actor's own
    fingers and the other arm in the held-out image are not scene the fit could know).
    heldout_align_steps: test-time pose alignment of the held-out view before its PSNR (the protocol of
    pose-free sparse-view evaluation, e.g. InstantSplat's: the actor's reported pose carries its own
    calibration error relative to the observer's); 0 = at the reported pose only.
    render: the settings of every render of the plan (``splat.RenderConfig``).  ``__post_init__`` writes it
    into ``fit.render`` and ``refine.render``, so one value reaches the fit, scoring, registration,
    refinement and the held-out metrics (whatever those two held before is replaced).
    """

    window: tuple[int, int] = (112, 84)
    # a 30-step fit wants faster scale/colour/opacity rates than 3DGS's 30k-step schedule: on Pick Mug the
    # training-view PSNR went 23.2 -> 26.1 dB (loss 0.057 -> 0.031) with these
    fit: FitConfig = FitConfig(num_gaussians=4000, steps=30, lr_log_scales=0.03, lr_sh=0.03, lr_opacity=0.1,
                               scale_factor=0.7)
    candidates: CandidateConfig = CandidateConfig()
    candidate_ik: ik.IKConfig = ik.IKConfig(n_seeds=16, n_iters=60, pos_tol=CAMERA_POS_TOL,
                                            rot_tol_deg=CAMERA_ROT_TOL_DEG)
    # One start and small steps (at most 6 cm / 9 deg over 30 steps).  Measured on unoccluded Pick Mug: the
    # match-score initialisation lands 4-11 cm / 13-20 deg from v*_demo, but eq. 7 with the descriptor-pyramid
    # stand-in for DINOv2 ranks views 130 deg away higher in some scenes (Spearman rho with the true distance
    # -0.38..0.30), so multi-start selection by loss and long refinements walked away from the demo view.
    top_k: int = 1
    max_features: int = 500
    refine: RefineConfig = RefineConfig(steps=30, trans_scale=0.002, rot_scale=0.005)
    render_batch: int = 24
    # 1024: the capacity every stage of the pipeline has rendered with (RenderConfig()'s default is 512)
    render: RenderConfig = RenderConfig(tile_capacity=1024)
    register_top: int = 3
    roles: str = "location"
    register_views: bool = True
    start_from_location: bool = False
    mask_arms: bool = True
    heldout_align_steps: int = 60

    def __post_init__(self):
        w, h = self.window
        if not (isinstance(w, int) and isinstance(h, int) and w >= 16 and h >= 16):
            raise ValueError(f"window must be two ints >= 16, got {self.window}")
        if self.top_k < 1 or self.render_batch < 1 or self.max_features < 8 or self.register_top < 0:
            raise ValueError("top_k and render_batch must be >= 1, max_features >= 8 and register_top >= 0")
        if not isinstance(self.heldout_align_steps, int) or self.heldout_align_steps < 0:
            raise ValueError(f"heldout_align_steps must be an int >= 0, got {self.heldout_align_steps!r}")
        if self.roles not in ROLE_METHODS:
            raise ValueError(f"roles must be one of {ROLE_METHODS}, got {self.roles!r}")
        if not isinstance(self.render, RenderConfig):
            raise ValueError(f"render must be a splat.RenderConfig, got {type(self.render).__name__}")
        # one render setting: pushed down rather than checked for agreement, so PipelineConfig(render=...)
        # and dataclasses.replace(config, render=...) need no matching edits of fit and refine
        object.__setattr__(self, "fit", dataclasses.replace(self.fit, render=self.render))
        object.__setattr__(self, "refine", dataclasses.replace(self.refine, render=self.render))

    @staticmethod
    def fast() -> "PipelineConfig":
        """A cheap preset for tests and quick looks: fewer Gaussians, steps and candidates."""
        base = PipelineConfig()
        return dataclasses.replace(
            base, window=(96, 72), fit=dataclasses.replace(base.fit, num_gaussians=2500, steps=15),
            candidates=CandidateConfig(radii=(0.28, 0.36), elevations_deg=(25.0, 40.0, 55.0),
                                       azimuths_deg=tuple(float(a) for a in range(0, 360, 30))),
            refine=dataclasses.replace(base.refine, steps=12))


@dataclasses.dataclass(frozen=True, eq=False)
class ViewPlan:
    """Everything ``plan_view`` computed (host arrays; poses (4, 4) robot frame, OpenCV cameras).

    valid / reason: whether a view was reached, else why not ('' when valid); observer / actor: arms;
    exploration, roles: stages 1-2; fit: FitResult (None if not reached); fit_views: the exploration
    indices of its views, in order (a repeated one stands in for a missing view); heldout_psnr /
    heldout_psnr_reported: dB on the actor's exploration view nearest the observer's, after test-time pose
    alignment / at its reported pose (``heldout_metrics``; nan if none); heldout_view: that view's index (-1
    if none); T_world_cam_heldout_aligned: its aligned pose (4, 4); centre: (3,) object centre; candidates,
    scores: stages 5-6; registration: the best candidates registered to the demo (None when off);
    init_source: 'candidate<i>', 'registered<i>' or 'located' (the start of refinement); refine: RefineResult;
    T_world_cam_init / _refined / _goal: the initialisation,
    the refined view, and the view finally driven to (a fallback when the refined one is unreachable);
    goal_source: 'refined', 'refined-start<k>', 'registered<i>', 'located', 'candidate<i>' or ''; moved: the
    observer was driven (``data`` advanced); reached: Observation there (None if not moved); work_camera: the centre
    window's camera; demo_window / demo_window_mask / grip_mask: eq. 7 inputs; renders: name -> (rgb,
    object mask) of the 3DGS at the initial and refined views; timings: stage -> wall seconds
    (exploration also as simulated seconds in ``exploration_sim_s``); compile_note: first-call JIT
    compiles are inside the timings of the first plan in a process.  render_overflow: stage -> the largest
    tile overflow of its renders (``Render.num_overflow``; stages "reconstruction", "initialisation" (scoring
    and registration), "refinement" (with the pictures in ``renders``), "heldout"; a stage that rendered
    nothing is absent); non-zero means truncated renders (``plan_view`` warns, RenderOverflowWarning).
    """

    valid: bool
    reason: str
    observer: str
    actor: str
    exploration: Exploration
    roles: RoleAssignment
    fit: FitResult | None = None
    fit_views: tuple = ()
    heldout_psnr: float = float("nan")
    heldout_psnr_reported: float = float("nan")
    heldout_view: int = -1
    T_world_cam_heldout_aligned: np.ndarray | None = None
    centre: np.ndarray | None = None
    candidates: Candidates | None = None
    scores: CandidateScores | None = None
    registration: Registration | None = None
    init_source: str = ""
    refine: RefineResult | None = None
    T_world_cam_init: np.ndarray | None = None
    T_world_cam_refined: np.ndarray | None = None
    T_world_cam_goal: np.ndarray | None = None
    goal_source: str = ""
    moved: bool = False
    reached: robot.Observation | None = None
    work_camera: Camera | None = None
    demo_window: np.ndarray | None = None
    demo_window_mask: np.ndarray | None = None
    grip_mask: np.ndarray | None = None
    renders: dict = dataclasses.field(default_factory=dict)
    timings: dict = dataclasses.field(default_factory=dict)
    exploration_sim_s: float = 0.0
    render_overflow: dict[str, int] = dataclasses.field(default_factory=dict)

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


# ---------------------------------------------------------------------------------------------- windows
def centre_window(camera: Camera, size: tuple[int, int]) -> tuple[int, int]:
    """Top-left corner (x0, y0) of the centred window of ``size`` = (w, h)."""
    w, h = size
    if w > camera.width or h > camera.height:
        raise ValueError(f"window {size} is larger than the {camera.width}x{camera.height} image")
    return (camera.width - w) // 2, (camera.height - h) // 2


def object_window(mask: np.ndarray, size: tuple[int, int]) -> tuple[int, int]:
    """Top-left corner of the window of ``size`` centred on the mask centroid, clamped inside the image
    (the image centre when the mask is empty)."""
    H, W = mask.shape
    w, h = size
    ys, xs = np.nonzero(mask)
    cx, cy = (xs.mean(), ys.mean()) if xs.size else (W / 2.0, H / 2.0)
    x0 = int(np.clip(round(cx - w / 2.0), 0, W - w))
    y0 = int(np.clip(round(cy - h / 2.0), 0, H - h))
    return x0, y0


def _cut(a: np.ndarray, x0: int, y0: int, size: tuple[int, int]) -> np.ndarray:
    return a[y0:y0 + size[1], x0:x0 + size[0]]


def _stack_cameras(cams: list[Camera]) -> Camera:
    return jax.tree_util.tree_map(lambda *xs: jnp.stack([jnp.asarray(x, jnp.float32) for x in xs]), *cams)


def demo_window(demo: robot.Observation, size: tuple[int, int]):
    """(rgb float32 (h, w, 3) in [0, 1], depth (h, w) metres, object mask (h, w) bool, window camera) of the
    window around the demo's object (matching is translation-invariant and eq. 7 re-centres, so it need not
    be the centre one)."""
    x0, y0 = object_window(demo.obj_mask, size)
    rgb = _cut(demo.rgb, x0, y0, size).astype(np.float32) / 255.0
    return rgb, _cut(demo.depth, x0, y0, size), _cut(demo.obj_mask, x0, y0, size), demo.camera.crop(x0, y0, *size)


# ---------------------------------------------------------------------------------------------- stages
def static_mask(obs, config: PipelineConfig) -> np.ndarray:
    """(H, W) bool: the pixels of ``obs`` (a robot.Observation) that show the static scene: all of them, or
    with ``config.mask_arms`` all but the arms' (segmentation), which move between captures."""
    if not config.mask_arms:
        return np.ones(obs.seg.shape, bool)
    return ~np.isin(obs.seg, aloha.ARM_LABEL_IDS)


def reconstruct(key, views: list, config: PipelineConfig) -> FitResult:
    """Stage 3: the sparse-view fit on object windows of ``views`` (robot.Observations, V >= 1);
    the object label (channel 0) comes from the segmentation; with ``config.mask_arms`` the arms' pixels
    are left out (``static_mask``).  With ``config.register_views`` the poses are first made consistent by
    ICP of the full frames (``geometry.register_views``) and the fit is aligned back to where the reported
    poses put the observed surface (``FitResult.T_robot_recon``)."""
    imgs, deps, labs, cams, masks = [], [], [], [], []
    for v in views:
        x0, y0 = object_window(v.obj_mask, config.window)
        imgs.append(_cut(v.rgb, x0, y0, config.window))
        deps.append(_cut(v.depth, x0, y0, config.window))
        labs.append(_cut(v.obj_mask, x0, y0, config.window).astype(np.float32)[..., None])
        cams.append(v.camera.crop(x0, y0, *config.window))
        masks.append(_cut(static_mask(v, config), x0, y0, config.window))
    T = host.to_se3(np.stack([v.T_world_cam_reported for v in views]))
    distinct = len({id(v) for v in views})  # a repeated view stands in for a missing one
    if not config.register_views or distinct < 2:
        return fit_gaussians(key, np.stack(imgs), np.stack(deps), T, _stack_cameras(cams), np.stack(labs), config.fit,
                             masks=np.stack(masks))
    # full frames: an object window alone (table and object) registers less reliably.  The arms stay in: ICP
    # trims them as outliers, and masking them moved exact poses by up to 5 mm (a different point sample)
    reg = register_views(key, np.stack([v.depth for v in views]), T, _stack_cameras([v.camera for v in views]))
    return fit_gaussians(key, np.stack(imgs), np.stack(deps), reg.T_world_cam, _stack_cameras(cams), np.stack(labs),
                         config.fit, T_world_cam_reported=T, masks=np.stack(masks))


def heldout_window(obs, config: PipelineConfig):
    """The object window of a held-out capture ``obs`` (robot.Observation): its camera, rgb (h, w, 3), depth
    (h, w) and static-scene mask (h, w) (``static_mask``), for (w, h) = ``config.window``."""
    x0, y0 = object_window(obs.obj_mask, config.window)
    return (obs.camera.crop(x0, y0, *config.window), _cut(obs.rgb, x0, y0, config.window),
            _cut(obs.depth, x0, y0, config.window), _cut(static_mask(obs, config), x0, y0, config.window))


def heldout_metrics(fit: FitResult, exploration: Exploration, observer_views: list, actor: str,
                    config: PipelineConfig) -> dict:
    """The reconstruction's held-out PSNR (``ViewPlan.heldout_psnr`` and ``heldout_psnr_reported``) on the
    actor's exploration view nearest the observer's: a novel view whose object side the observer saw at
    least partly (60 deg from its nearest one).  Pixels: the static scene the fit could draw (covered,
    alpha > 0.5, less the arms' pixels with ``config.mask_arms``), inside the object window.  Returns keys
    heldout_view, heldout_psnr (after ``config.heldout_align_steps`` of test-time pose alignment, the Gaussians
    frozen; = the reported-pose value when 0), heldout_psnr_reported, T_world_cam_heldout_aligned, and
    num_overflow (int, the largest tile overflow of its renders; not a ViewPlan field: ``plan_view`` files it
    under ``render_overflow["heldout"]``); {} when the actor saw the object in none of its views."""
    held = [i for i in exploration.of_arm(actor) if exploration.reached[i] and exploration.views[i].obj_mask.any()]
    if not held:
        return {}
    obs_c = np.stack([exploration.views[i].T_world_cam_reported[:3, 3] for i in observer_views])
    near = min(held, key=lambda i: np.min(np.linalg.norm(obs_c - exploration.views[i].T_world_cam_reported[:3, 3],
                                                         axis=1)))
    v = exploration.views[near]
    cam, img, depth, static = heldout_window(v, config)
    T_rep = host.to_se3(v.T_world_cam_reported)
    T_al = T_rep
    overflow = 0
    if config.heldout_align_steps > 0:
        al = align_heldout_pose(fit, cam, img, depth, T_rep, steps=config.heldout_align_steps, render=config.render,
                                mask=static)
        T_al, overflow = al.pose, al.num_overflow
        if not np.all(np.isfinite(np.asarray(T_al.wxyz_xyz))):
            T_al = T_rep  # a diverged alignment (nothing drawn to align on): the reported pose, never NaN
    out = {"heldout_view": int(near), "T_world_cam_heldout_aligned": host.to_matrix(T_al)}
    for key, T in (("heldout_psnr_reported", T_rep), ("heldout_psnr", T_al)):
        # the PSNR's render is this one (same pose and settings), so its overflow is counted here
        seen = render_in_robot_frame(fit, cam, T, render=config.render)
        overflow = max(overflow, int(seen.num_overflow))
        covered = static & (np.asarray(seen.alpha) > 0.5)
        out[key] = (float(heldout_psnr(fit, cam, img, T, mask=jnp.asarray(covered), render=config.render))
                    if covered.any() else float("nan"))
    out["num_overflow"] = overflow
    return out


def object_centre(fit: FitResult, min_opacity: float = 0.3):
    """Stage 4: centre (3,) of the axis-aligned box of the object-labelled, visible Gaussians (robot
    frame), and whether any exist."""
    g = fit.gaussians
    lab = np.asarray(g.features[:, 0]) > 0.5
    op = 1.0 / (1.0 + np.exp(-np.asarray(g.opacity_logits)))
    sel = lab & (op > min_opacity)
    if not sel.any():
        return np.zeros(3), False
    pts = np.asarray(fit.T_robot_recon.apply(jnp.asarray(g.means[sel])), np.float64)
    return 0.5 * (pts.min(0) + pts.max(0)), True


def _to_recon(fit: FitResult, T_robot_cam: np.ndarray) -> SE3:
    return fit.T_robot_recon.inverse().transform_pose(host.to_se3(T_robot_cam))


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


def _object_window_camera(camera: Camera, T_world_cam: np.ndarray, point: np.ndarray, size) -> Camera:
    """The ``size`` window of ``camera`` at ``T_world_cam`` centred on where ``point`` (3,) projects (clamped)."""
    p = np.linalg.inv(T_world_cam) @ np.append(point, 1.0)
    z = max(p[2], 1e-3)
    u = float(camera.fx) * p[0] / z + float(camera.cx)
    v = float(camera.fy) * p[1] / z + float(camera.cy)
    x0 = int(np.clip(round(u - size[0] / 2.0), 0, camera.width - size[0]))
    y0 = int(np.clip(round(v - size[1] / 2.0), 0, camera.height - size[1]))
    return camera.crop(x0, y0, *size)


def _feasible_fn(calib, arm, checker, data, config: PipelineConfig):
    """T_world_cam SE3 (B,) -> (B,) bool: believed-IK reachable and collision-free for ``arm``."""
    adr = checker.scene.arm_qpos_adr[arm]

    def fn(T: SE3):
        M = host.to_matrix(T)
        q, ok, _, _ = robot.camera_ik(calib, arm, M, config=config.candidate_ik)
        qt = robot.true_joints(calib, arm, q)
        out = np.zeros(len(M), bool)
        qpos = data.qpos.copy()
        for i in np.nonzero(ok)[0]:
            qpos[adr] = qt[i]
            out[i] = not checker.in_collision(qpos)
        return out

    return fn


def plan_view(task: Task, ts: TaskScene, data: mujoco.MjData, calib: noise.Calibration, demo: robot.Observation, *,
              exploration: Exploration | None = None, roles: RoleAssignment | None = None,
              force_actor: str | None = None, config: PipelineConfig = PipelineConfig(),
              renderer: SceneRenderer | None = None, checker: motion.CollisionChecker | None = None, seed: int = 0,
              progress: Callable[[str], None] | None = None) -> ViewPlan:
    """Stages 1-8 for the current scene in ``data`` (advanced in place by the robot's motions).

    demo: the demonstration capture at v*_demo (its rgb, obj_mask and camera are used);
    exploration / roles: reuse stages 1-2 when given; force_actor: fix the actor (tasks whose tool is
    already in one gripper); progress: called with a short message as each stage starts.
    Degenerate cases (nothing seen, no matches, no feasible candidate, unreachable goal) give
    ``valid=False`` with a reason; nothing raises for them and no pose is NaN.
    """
    say = progress or (lambda msg: None)
    renderer = SceneRenderer(ts.scene) if renderer is None else renderer
    checker = motion.CollisionChecker(ts.scene) if checker is None else checker
    timings: dict[str, float] = {}
    key = jax.random.PRNGKey(seed)

    def clock(name, t0):
        timings[name] = time.perf_counter() - t0

    # 1. exploration
    t0 = time.perf_counter()
    if exploration is None:
        say("exploring: six views, two at a time")
        exploration = explore(task, ts, data, calib, demo.camera, renderer=renderer, checker=checker, seed=seed)
    clock("exploration", t0)
    # 2. roles
    say("assigning observer and actor")
    t0 = time.perf_counter()
    if roles is None:
        roles = exploration_roles(jax.random.fold_in(key, 2), demo, exploration, method=config.roles)
    if force_actor is not None and roles.actor != force_actor:
        roles = dataclasses.replace(roles, actor=force_actor, observer=roles.actor)  # the two swap
    clock("roles", t0)
    observer, actor = roles.observer, roles.actor
    overflow: dict[str, int] = {}
    base = dict(observer=observer, actor=actor, exploration=exploration, roles=roles, timings=timings,
                exploration_sim_s=exploration.sim_seconds, render_overflow=overflow)
    idx = [i for i in exploration.of_arm(observer) if exploration.reached[i] and exploration.views[i].obj_mask.any()]
    if not idx:
        return ViewPlan(False, "the observer saw the object in none of its exploration views", **base)
    # 3. reconstruction
    say(f"reconstructing from {len(idx)} observer views")
    t0 = time.perf_counter()
    # always three views, so the fit compiles once: a missing view is replaced by the observer's best one
    # (counted twice; the paper's setting always has three)
    best_first = sorted(idx, key=lambda i: -float(np.asarray(roles.view_scores[observer])[
        exploration.of_arm(observer).index(i)]))
    fit_views = tuple(idx + [best_first[0]] * (3 - len(idx)))
    fit = reconstruct(key, [exploration.views[i] for i in fit_views], config)
    jax.block_until_ready(fit.losses)
    clock("reconstruction", t0)
    _record_overflow(overflow, "reconstruction", fit.num_overflow, config)
    base.update(fit=fit, fit_views=fit_views)
    if bool(fit.valid):
        t0 = time.perf_counter()
        held = heldout_metrics(fit, exploration, idx, actor, config)
        if "num_overflow" in held:
            _record_overflow(overflow, "heldout", held.pop("num_overflow"), config)
        base.update(held)
        timings["heldout_eval"] = time.perf_counter() - t0  # an evaluation, not a stage: not in compute_seconds
    else:
        return ViewPlan(False, "the reconstruction failed (non-finite loss or ill-posed alignment)", **base)
    # 4. centre
    t0 = time.perf_counter()
    centre, ok = object_centre(fit)
    clock("centre", t0)
    base["centre"] = centre
    if not ok:
        return ViewPlan(False, "no object Gaussians in the reconstruction (empty object mask)", **base)
    # 5. candidates
    say("sampling candidate views and checking reachability")
    t0 = time.perf_counter()
    feasible = _feasible_fn(calib, observer, checker, data, config)
    cands = filter_feasible(hemisphere_candidates(centre, config.candidates), feasible)
    clock("candidates", t0)
    base["candidates"] = cands
    if cands.num_feasible == 0:
        return ViewPlan(False, "no feasible candidate view", **base)
    # 6. initialisation
    x0, y0 = centre_window(demo.camera, config.window)
    work = demo.camera.crop(x0, y0, *config.window)
    d_rgb, d_depth, d_mask, d_cam = demo_window(demo, config.window)
    grip = gripper_mask(renderer, observer, intrinsics=work)
    base.update(work_camera=work, demo_window=d_rgb, demo_window_mask=d_mask, grip_mask=grip)
    say(f"rendering and scoring {cands.num_feasible} feasible candidates")
    t0 = time.perf_counter()
    cands_recon = dataclasses.replace(cands, T_world_cam=_to_recon(fit, host.to_matrix(cands.T_world_cam)))
    scores = score_candidates(fit.gaussians, work, cands_recon, d_rgb, d_mask,
                              matcher=SiftMatcher(max_features=config.max_features), batch_size=config.render_batch,
                              render=config.render)
    init_overflow = scores.num_overflow
    base["scores"] = scores
    if not scores.valid:
        clock("initialisation", t0)
        _record_overflow(overflow, "initialisation", init_overflow, config)
        return ViewPlan(False, scores.reason, **base)
    top = scores.top_k(config.top_k)
    allc = host.to_matrix(cands.T_world_cam)
    starts_world = allc[top]
    init_source = f"candidate{int(top[0])}"
    if config.register_top > 0:
        # jump from the best candidates to the view their matches with the demo imply; keep a jump only
        # where it is feasible and scores at least as well as the best candidate (the paper's criterion)
        say(f"registering the best {config.register_top} candidates to the demonstration")
        top_r = scores.top_k(config.register_top)
        reg = register_to_demo(jax.random.fold_in(key, 1), fit.gaussians, work,
                               host.to_matrix(_to_recon(fit, allc[top_r])), d_rgb, d_depth, d_mask, d_cam,
                               SiftMatcher(max_features=config.max_features), render=config.render)
        init_overflow = max(init_overflow, reg.num_overflow)
        base["registration"] = reg
        T_reg = host.to_matrix(fit.T_robot_recon.transform_pose(host.to_se3(reg.T_recon_cam)))  # robot frame
        ok = np.nonzero(reg.valid)[0]
        if ok.size:
            ok = ok[np.asarray(feasible(host.to_se3(T_reg[ok])), bool)]
        if ok.size:
            # score each registered view on a window around its object, as the demo window is around the
            # demo's: a registered view need not centre the object, and the centre window would cut it
            rend = [_render_view(fit, _object_window_camera(demo.camera, T_reg[i], centre, config.window), T_reg[i],
                                 config.render) for i in ok]
            init_overflow = max([init_overflow] + [r[2] for r in rend])
            s_reg = match_scores(SiftMatcher(max_features=config.max_features), d_rgb, d_mask, [r[0] for r in rend],
                                 [r[1] for r in rend])
            j = int(np.argmax(s_reg))
            if s_reg[j] >= scores.scores[top[0]]:
                starts_world = np.concatenate([T_reg[ok[j]][None], starts_world[:-1]])
                init_source = f"registered{int(top_r[ok[j]])}"
    loc = roles.location
    if config.start_from_location and loc is not None and loc.valid:
        T_loc = np.asarray(loc.T_world_cam, np.float64)
        if bool(np.asarray(feasible(host.to_se3(T_loc[None])), bool)[0]):
            starts_world = np.concatenate([T_loc[None], starts_world[:-1]])
            init_source = "located"
    clock("initialisation", t0)
    _record_overflow(overflow, "initialisation", init_overflow, config)
    T_init = starts_world[0]
    base.update(T_world_cam_init=T_init, init_source=init_source)
    # 7. refinement (in the reconstruction frame; feasibility judged in the robot frame)
    say(f"refining the best {len(top)} views by gradient descent (eq. 7)")
    t0 = time.perf_counter()
    starts = _to_recon(fit, starts_world)

    def feasible_recon(T_recon: SE3):
        return feasible(fit.T_robot_recon.transform_pose(T_recon))

    ref = refine_views(fit.gaussians, work, starts, d_rgb, d_mask, grip, config=config.refine,
                       feasible_fn=feasible_recon)
    clock("refinement", t0)
    T_ref = host.to_matrix(fit.T_robot_recon.transform_pose(ref.pose))
    base.update(refine=ref, T_world_cam_refined=T_ref)
    pictures = {"initial": _render_view(fit, work, T_init, config.render),
                "refined": _render_view(fit, work, T_ref, config.render)}
    base["renders"] = {name: p[:2] for name, p in pictures.items()}
    _record_overflow(overflow, "refinement", max([ref.num_overflow] + [p[2] for p in pictures.values()]), config)
    # 8. move: the refined view, else the other refined starts, else a registered start, else the scored
    # candidates in order
    say("moving the observer")
    t0 = time.perf_counter()
    goals = [("refined", T_ref)] if ref.valid else []
    fin = host.to_matrix(fit.T_robot_recon.transform_pose(ref.final_poses))
    for k in np.argsort(ref.final_losses):
        if int(k) != ref.start:
            goals.append((f"refined-start{int(k)}", fin[int(k)]))
    if init_source.startswith("registered") or init_source == "located":
        goals.append((init_source, T_init))
    goals += [(f"candidate{int(i)}", allc[int(i)]) for i in scores.top_k(8)]
    q_now = data.qpos[ts.scene.arm_qpos_adr[observer]].copy()
    reached = None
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
        robot.drive(task, ts, data, {observer: plan.path})
        reached = robot.capture(renderer, task, ts, data, calib, observer, demo.camera)
        base.update(T_world_cam_goal=T_goal, goal_source=source, moved=True, reached=reached)
        break
    clock("move", t0)
    if reached is None:
        return ViewPlan(False, "no refined or candidate view could be reached without collision", **base)
    # valid = a view was reached; a fallback from an invalid refinement says so in the reason
    reason = "" if ref.valid else f"refinement invalid ({ref.reason}); moved to {base['goal_source']}"
    return ViewPlan(True, reason, **base)
