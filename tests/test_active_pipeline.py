"""The active-vision loop: image windows, per-view crop cameras in the fit, degenerate plans, and the whole
of ``plan_view`` on Pick Mug (one scene in the default suite; the 20-scene acceptance rates are slow tests,
also measured by benchmarks/bench_pipeline.py)."""

import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from obact_jax import robot  # noqa: E402
from obact_jax.active.explore import Exploration  # noqa: E402
from obact_jax.active.images import Window  # noqa: E402
from obact_jax.active.pipeline import PipelineConfig, plan_view  # noqa: E402
from obact_jax.active.roles import RoleAssignment  # noqa: E402
from obact_jax.geometry import project  # noqa: E402
from obact_jax.sim import aloha  # noqa: E402
from obact_jax.evaluate.views import fit_pose_errors  # noqa: E402
from obact_jax.geometry.se3 import SE3  # noqa: E402
from obact_jax.splat.fit import init_from_rgbd  # noqa: E402

CAM = aloha.wrist_camera(320, 240)


def test_crop_camera_projects_like_the_full_image():
    pts = jnp.array([[0.02, -0.01, 0.3], [-0.05, 0.04, 0.5], [0.0, 0.0, 0.4]])
    crop = CAM.crop(100, 60, 96, 72)
    assert (crop.width, crop.height) == (96, 72)
    uv_full, _, _ = project(CAM, pts)
    uv_crop, _, _ = project(crop, pts)
    np.testing.assert_allclose(np.asarray(uv_crop), np.asarray(uv_full) - np.array([100, 60]), atol=1e-4)
    with pytest.raises(ValueError, match="crop window"):
        CAM.crop(300, 0, 96, 72)
    with pytest.raises(ValueError, match="positive"):
        CAM.crop(0, 0, 0, 72)


def test_windows_centre_on_the_object_and_stay_inside():
    assert Window.centred(CAM, (112, 84)) == Window(104, 78, 112, 84)
    m = np.zeros((240, 320), bool)
    m[100:120, 200:230] = True
    win = Window.around_mask(m, (96, 72))
    assert abs((win.x0 + 48) - 214.5) <= 1 and abs((win.y0 + 36) - 109.5) <= 1
    assert win.cut(m).shape == (72, 96) and win.cut(m).sum() == m.sum()  # the whole object is inside
    assert win.camera(CAM) == CAM.crop(win.x0, win.y0, 96, 72)
    m[:] = False
    m[0:5, 315:320] = True  # a corner: the window is clamped inside the image
    assert Window.around_mask(m, (96, 72)) == Window(320 - 96, 0, 96, 72)
    assert Window.around_mask(np.zeros((240, 320), bool), (96, 72)) == Window(112, 84, 96, 72)  # empty: centre
    with pytest.raises(ValueError, match="larger than"):
        Window.centred(CAM, (400, 84))


def test_point_window_centres_where_the_point_projects():
    from obact_jax.geometry import look_at
    T = np.asarray(look_at(jnp.array([0.3, 0.1, 0.4]), jnp.zeros(3)).as_matrix(), np.float64)
    p = np.array([0.02, -0.01, 0.0])
    uv, _, _ = project(CAM, jnp.asarray((np.linalg.inv(T) @ np.append(p, 1.0))[:3]))
    win = Window.around_point(CAM, T, p, (96, 72))
    assert abs(win.x0 + 48 - float(uv[0])) <= 0.5 + 1e-4 and abs(win.y0 + 36 - float(uv[1])) <= 0.5 + 1e-4
    behind = Window.around_point(CAM, T, 2 * T[:3, 3] - 0.5 * T[:3, 2], (96, 72))  # behind: clamped, not NaN
    assert 0 <= behind.x0 <= 320 - 96 and 0 <= behind.y0 <= 240 - 72


def test_fit_init_with_per_view_crop_cameras_lifts_the_right_points():
    # a tilted plane seen by one camera: the window's crop camera must lift the window's pixels onto it
    rng = np.random.default_rng(0)
    u, v = np.meshgrid(np.arange(320) + 0.5, np.arange(240) + 0.5)
    depth = (0.4 + 0.0005 * (u - 160) + 0.0003 * (v - 120)).astype(np.float32)
    img = rng.random((240, 320, 3)).astype(np.float32)
    x0, y0, w, h = 150, 90, 64, 48
    crops = [(0, 0), (x0, y0)]
    cams = [CAM.crop(a, b, w, h) for a, b in crops]
    batched = jax.tree_util.tree_map(lambda *xs: jnp.stack([jnp.asarray(x, jnp.float32) for x in xs]), *cams)
    imgs = np.stack([img[b:b + h, a:a + w] for a, b in crops])
    deps = np.stack([depth[b:b + h, a:a + w] for a, b in crops])
    T = SE3.identity((2,), jnp.float32)
    g = init_from_rgbd(jax.random.PRNGKey(0), imgs, deps, T, batched, num_gaussians=500)
    # every Gaussian projects (full camera) onto a pixel whose depth equals its z
    uv, z, _ = project(CAM, g.means)
    uv, z = np.asarray(uv), np.asarray(z)
    col, row = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
    inside_a = (col < w) & (row < h)
    inside_b = (col >= x0) & (col < x0 + w) & (row >= y0) & (row < y0 + h)
    assert np.all(inside_a | inside_b)
    assert inside_b.sum() > 100 and inside_a.sum() > 100  # both windows contributed
    np.testing.assert_allclose(z, depth[row, col], atol=2e-3)
    with pytest.raises(ValueError, match="one per view"):
        init_from_rgbd(jax.random.PRNGKey(0), imgs[:1], deps[:1], SE3.identity((1,), jnp.float32), batched,
                       num_gaussians=100)


@pytest.fixture(scope="module")
def mug():
    from obact_jax.sim import noise
    from obact_jax.sim.tasks import TaskConfig, get_task
    task = get_task("pick_mug")
    cfg = TaskConfig(occluders=True)
    ts = task.build(cfg)
    return task, ts, cfg, noise.perfect_calibration()


def _blank_observation(arm: str) -> robot.Observation:
    z = np.zeros((240, 320))
    return robot.Observation(arm, np.zeros((240, 320, 3), np.uint8), z.astype(np.float32), z.astype(np.int32),
                             z.astype(bool), CAM, np.eye(4), np.eye(4), np.zeros(6), 0.0)


def test_plan_without_any_object_view_is_invalid_with_a_reason(mug):
    task, ts, cfg, calib = mug
    state = task.randomise(0, cfg)
    data = task.reset(ts, state)
    arms = ("left",) * 3 + ("right",) * 3
    expl = Exploration(tuple(_blank_observation(a) for a in arms), arms, np.ones(6, bool), np.tile(np.eye(4), (6, 1, 1)),
                       0.0, 0.0)
    roles = RoleAssignment("left", "right", {"left": np.zeros(3), "right": np.zeros(3)}, {"left": 0.0, "right": 0.0},
                           False, "no matches")
    demo = _blank_observation("left")
    plan = plan_view(task, ts, data, calib, demo, exploration=expl, roles=roles, config=PipelineConfig.fast())
    assert not plan.valid and "none of its exploration views" in plan.reason
    assert plan.reached is None and plan.move is None


@pytest.fixture(scope="module")
def mug_demo(mug):
    """The robot's demonstration, recorded in another scene of the task (the object elsewhere, no
    occluders), as trajectory transfer records it: the test scene's own v*_demo may stand in an occluder."""
    from obact_jax.evaluate.tt_demo import record_tt_demo
    task, _, _, calib = mug
    return record_tt_demo(task, calib, camera=CAM, verify=False)


@pytest.fixture(scope="module")
def mug_plan(mug, mug_demo):
    from obact_jax.sim.render import SceneRenderer
    task, ts, cfg, calib = mug
    state = task.randomise(0, cfg)
    renderer = SceneRenderer(ts.scene)
    demo = mug_demo.obs
    data = task.reset(ts, state)
    plan = plan_view(task, ts, data, calib, demo, config=PipelineConfig.fast(), renderer=renderer)
    return demo, state, renderer, plan


def test_plan_view_end_to_end_on_pick_mug(mug_plan):
    """Stages 1-8 on one occluded scene: a valid plan, lower eq.-7 loss after refinement, a reached view
    that shows the key part, finite numbers everywhere."""
    demo, _, _, plan = mug_plan
    assert demo.obj_mask.sum() > 500
    assert plan.valid, plan.reason
    assert plan.move is not None and plan.reached is plan.move.observation
    assert plan.refine.loss <= plan.refine.initial_losses[plan.refine.start] + 1e-6
    # issue 6's reconstruction criterion, on the actor's view nearest the observer's (a novel view 60 deg from
    # the nearest training view), the arms' pixels left out; measured 21.6 dB aligned, 21.1 at the reported pose
    assert plan.heldout_psnr >= 20.0 and np.isfinite(plan.heldout_psnr_reported), plan.heldout_psnr
    assert plan.heldout_psnr >= plan.heldout_psnr_reported - 0.5  # with perfect calibration there is little to align
    assert np.all(np.isfinite(plan.move.T_world_cam_goal))
    assert plan.reached.key_visibility > 0.3 and plan.reached.key_pixels > 0
    assert set(plan.timings) >= {"exploration", "roles", "reconstruction", "initialisation", "refinement", "move"}
    # perfect calibration here: the registration of the observer views must keep exact poses exact (the
    # slow acceptance test checks it corrects noisy ones)
    assert len(set(plan.reconstruction.views)) >= 2
    rep, fitted = fit_pose_errors(plan)
    assert np.all(rep[:, 0] < 1e-5) and np.all(fitted[:, 0] < 1e-3) and np.all(fitted[:, 1] < 0.1), fitted
    # every render of every stage was exact at the pipeline's tile capacity
    assert set(plan.render_overflow) == {"reconstruction", "heldout", "initialisation", "refinement"}
    assert plan.max_render_overflow == 0, plan.render_overflow


def test_grids_plan_without_the_heldout_evaluation_under_the_same_keys(mug, mug_plan, monkeypatch):
    """PipelineConfig.heldout=False skips the held-out metrics (an evaluation the grids do not record) and
    nothing else: the repr, so every stored key, is the defaults'; the plan is valid without them."""
    from obact_jax.active import pipeline
    from obact_jax.evaluate.config import EvalConfig, grid_pipeline_config

    grid = grid_pipeline_config()
    assert grid.heldout is False and PipelineConfig().heldout is True
    assert repr(grid) == repr(PipelineConfig()) and grid_pipeline_config(PipelineConfig.fast()) == PipelineConfig.fast()
    assert EvalConfig().run_settings()["pipeline_config"] == repr(PipelineConfig())
    with pytest.raises(ValueError, match="heldout must be a bool"):
        PipelineConfig(heldout=1)
    task, ts, cfg, calib = mug
    demo, state, renderer, done = mug_plan
    monkeypatch.setattr(pipeline, "heldout_metrics", lambda *a, **k: pytest.fail("heldout=False evaluated"))
    plan = plan_view(task, ts, task.reset(ts, state), calib, demo, exploration=done.exploration, roles=done.roles,
                     config=dataclasses.replace(PipelineConfig.fast(), heldout=False), renderer=renderer)
    assert plan.valid, plan.reason
    assert plan.heldout is None and np.isnan(plan.heldout_psnr)
    assert "heldout_eval" not in plan.timings and "heldout" not in plan.render_overflow


@pytest.mark.slow
def test_the_heldout_evaluation_changes_nothing_the_plan_decides(mug, mug_plan):
    """The same scene, exploration and roles planned with and without the held-out metrics: the same
    initial, refined and goal views, bit for bit."""
    task, ts, cfg, calib = mug
    demo, state, renderer, done = mug_plan
    plans = [plan_view(task, ts, task.reset(ts, state), calib, demo, exploration=done.exploration, roles=done.roles,
                       config=dataclasses.replace(PipelineConfig.fast(), heldout=h), renderer=renderer)
             for h in (True, False)]
    assert plans[0].heldout is not None and plans[1].heldout is None
    first, second = ([np.asarray(x) for x in (p.initialisation.T_world_cam_init, p.refinement.T_world_cam,
                                              p.move.T_world_cam_goal)] for p in plans)
    for x, y in zip(first, second):
        np.testing.assert_array_equal(x, y)


@pytest.mark.slow
def test_tile_overflow_reaches_the_plan_and_warns(mug, mug_plan):
    """A tiny tile capacity truncates the renders: each stage's largest overflow reaches the plan and
    plan_view warns, naming the stage and the knob.  Slow (about 100 s: a new static render config
    recompiles every stage); the stages' own overflow counts are tested in the default suite (test_splat_fit,
    test_active_score, test_active_refine) and the end-to-end test checks the plan's zero overflow."""
    from obact_jax.active.candidates import CandidateConfig
    from obact_jax.splat import RenderConfig, RenderOverflowWarning
    task, ts, cfg, calib = mug
    demo, state, renderer, done = mug_plan
    fast = PipelineConfig.fast()
    tiny = dataclasses.replace(
        fast, render=RenderConfig(tile_capacity=4), fit=dataclasses.replace(fast.fit, steps=2),
        refine=dataclasses.replace(fast.refine, steps=2), heldout_align_steps=2, register_top=1,
        candidates=CandidateConfig(radii=(0.32,), elevations_deg=(40.0,), azimuths_deg=(0.0, 90.0, 180.0, 270.0)))
    assert tiny.fit.render == tiny.refine.render == RenderConfig(tile_capacity=4)
    data = task.reset(ts, state)
    with pytest.warns(RenderOverflowWarning, match="reconstruction.*PipelineConfig.render.tile_capacity"):
        plan = plan_view(task, ts, data, calib, demo, exploration=done.exploration, roles=done.roles, config=tiny,
                         renderer=renderer)
    assert plan.render_overflow["reconstruction"] == plan.fit.num_overflow > 0
    assert plan.render_overflow["heldout"] > 0
    if plan.initialisation is not None:
        assert plan.render_overflow["initialisation"] >= plan.initialisation.scores.num_overflow > 0
    if plan.refine is not None:
        assert plan.render_overflow["refinement"] >= plan.refine.num_overflow > 0
    assert plan.max_render_overflow == max(plan.render_overflow.values())


@dataclasses.dataclass(frozen=True, eq=False)
class _CountingMatcher:
    """SiftMatcher that records the size of every image b it is called on (hashable by identity)."""

    inner: object
    calls: list = dataclasses.field(default_factory=list)

    def __call__(self, img_a, img_b, mask_a=None, mask_b=None):
        self.calls.append(np.shape(img_b)[:2])
        return self.inner(img_a, img_b, mask_a, mask_b)


def test_the_matchers_of_the_config_are_the_ones_plan_view_calls(mug, mug_plan):
    """PipelineConfig.matcher scores and registers the renders (window-sized images), role_matcher assigns the
    roles on the real captures (full frames): plan_view builds no matcher of its own."""
    from obact_jax.vision import SiftMatcher
    task, ts, cfg, calib = mug
    demo, state, renderer, done = mug_plan
    renders, real = _CountingMatcher(SiftMatcher(max_features=500)), _CountingMatcher(SiftMatcher())
    # only the matchers differ from the fast preset, so every jitted stage is the one mug_plan compiled
    config = dataclasses.replace(PipelineConfig.fast(), matcher=renders, role_matcher=real)
    data = task.reset(ts, state)
    plan = plan_view(task, ts, data, calib, demo, exploration=done.exploration, config=config, renderer=renderer)
    w, h = config.window
    assert real.calls and set(real.calls) == {(240, 320)}  # the roles: exploration captures
    assert plan.initialisation is not None, plan.reason
    scored = int(np.sum(np.asarray(plan.initialisation.scores.scores) > 0))
    assert len(renders.calls) >= max(scored, 1) and set(renders.calls) == {(h, w)}  # renders: windows only
    with pytest.raises(ValueError, match="Matcher"):
        PipelineConfig(matcher="sift")


def test_start_from_location_refines_from_the_located_demo_camera(mug, mug_demo, mug_plan):
    """With start_from_location the refinement starts at the demo camera the roles located (the demo camera
    carried to the test object: v*_demo relative to it, up to the registration), not at a candidate."""
    from obact_jax.geometry import host, pose_error
    task, ts, cfg, calib = mug
    demo, state, renderer, plan0 = mug_plan
    loc = plan0.roles.location
    assert loc is not None and loc.valid, "the demo view registers to some exploration view of the test scene"
    # the demo camera in the test object's frame (truth, to score the location)
    want = state.T_world_obj @ host.inv(mug_demo.T_world_obj) @ demo.T_world_cam_true
    err = pose_error(loc.T_world_cam, want)
    assert err[0] < 0.02 and err[1] < 3.0, err
    data = task.reset(ts, state)
    plan = plan_view(task, ts, data, calib, demo, exploration=plan0.exploration, roles=plan0.roles,
                     config=dataclasses.replace(PipelineConfig.fast(), start_from_location=True), renderer=renderer)
    assert plan.valid, plan.reason
    assert plan.initialisation.init_source == "located"
    np.testing.assert_allclose(plan.initialisation.T_world_cam_init, loc.T_world_cam, atol=1e-9)
    assert plan0.initialisation.init_source != "located"  # off by default


def _run_scenes(occluders: bool, n: int):
    import jax
    from obact_jax.evaluate.tt_demo import DEMO_SEED, record_tt_demo
    from obact_jax.evaluate.views import demo_view_error, nearer_arm
    from obact_jax.sim import motion, noise
    from obact_jax.sim.render import SceneRenderer
    from obact_jax.sim.tasks import TaskConfig, get_task
    task = get_task("pick_mug")
    ts = task.build(TaskConfig(occluders=occluders))
    renderer, checker = SceneRenderer(ts.scene), motion.CollisionChecker(ts.scene)
    out = []
    seeds = [s for s in range(3 * n) if task.randomise(s, ts.config).demo_reachable][:n]  # a real demo capture
    assert len(seeds) == n
    demo_renderer = SceneRenderer(task.build(TaskConfig()).scene)
    for seed in seeds:
        state = task.randomise(seed, ts.config)
        calib = noise.sample_calibration(jax.random.PRNGKey(seed))
        # the robot's demonstration, recorded in another scene (bench_pipeline's --demo-scene other)
        demo = record_tt_demo(task, calib, seed=DEMO_SEED + seed, camera=CAM, verify=False,
                              renderer=demo_renderer).obs
        data = task.reset(ts, state)
        plan = plan_view(task, ts, data, calib, demo, renderer=renderer, checker=checker, seed=seed)
        err = (demo_view_error(task, task.object_pose(ts, data), plan.reached.T_world_cam_true)
               if plan.reached is not None else (np.inf, np.inf))
        best = plan.exploration.views[plan.best_exploration_view()]
        out.append(dict(plan=plan, nearer=nearer_arm(task, state), err=err,
                        px_best=best.key_pixels, px_reached=plan.reached.key_pixels if plan.reached is not None else 0))
    return out


@pytest.mark.slow
def test_acceptance_occluded_reached_view_shows_more_of_the_key_part():
    """Issue 6: with occluders, the reached view shows more of the key part (visible key-part pixels) than the
    best exploration view in >= 80 % of 20 scenes; refinement never raises the loss; roles pick the nearer arm
    >= 90 %.  (``bench_pipeline`` measures the same scenes: 20/20 at ee3fd22.)"""
    res = _run_scenes(True, 20)
    gain = np.mean([r["px_reached"] > r["px_best"] for r in res])
    roles = np.mean([r["plan"].observer == r["nearer"] for r in res])
    lowered = [r["plan"].refine.loss <= r["plan"].refine.initial_losses[r["plan"].refine.start] + 1e-6
               for r in res if r["plan"].refine is not None]
    assert all(lowered)
    assert roles >= 0.9, f"observer = nearer arm in {roles:.0%}"
    assert gain >= 0.8, f"visibility gain in {gain:.0%}"


@pytest.mark.slow
def test_acceptance_unoccluded_reached_view_near_the_demo_view():
    """Issue 6: without occluders the reached view is within 10 cm / 20 deg of v*_demo in >= 80 % of 20; the
    reconstruction's poses are nearer the truth than the reported ones (relative to the first view: the arm's
    common offset is unobservable) in every scene; held-out PSNR (``heldout_metrics``) >= 20 dB in >= 80 %."""
    res = _run_scenes(False, 20)
    psnr = np.array([r["plan"].heldout_psnr for r in res])
    assert np.mean(psnr >= 20.0) >= 0.8 and np.median(psnr) >= 20.0, np.round(psnr, 1)
    for r in res:
        if len(set(r["plan"].reconstruction.views)) >= 2:
            rep, fitted = fit_pose_errors(r["plan"])
            assert np.all(fitted[:, 0] < rep[:, 0]), (rep, fitted)
    ok = np.mean([r["err"][0] <= 0.10 and r["err"][1] <= 20.0 for r in res])
    assert ok >= 0.8, f"within 10 cm / 20 deg in {ok:.0%}: {[tuple(np.round(r['err'], 3)) for r in res]}"


def test_demo_view_is_recorded_only_where_the_observer_reaches_it():
    from obact_jax.robot import record_demo_view
    from obact_jax.evaluate.views import demo_view_error
    from obact_jax.sim import noise
    from obact_jax.sim.render import SceneRenderer
    from obact_jax.sim.tasks import TaskConfig, get_task

    task = get_task("pick_mug")
    ts = task.build(TaskConfig())
    renderer = SceneRenderer(ts.scene)
    states = [task.randomise(s, ts.config) for s in range(12)]
    flags = [st.demo_reachable for st in states]
    assert any(flags) and not all(flags)  # Pick Mug's full-circle yaw puts v*_demo out of reach in some scenes
    calib = noise.perfect_calibration()
    ok = states[flags.index(True)]
    demo = record_demo_view(task, ts, ok, calib, renderer, aloha.wrist_camera(64, 48)).obs
    err = demo_view_error(task, ok.T_world_obj, demo.T_world_cam_true)
    assert err[0] < 0.01 and err[1] < 2.0  # the capture is at v*_demo
    # the handle is in view: visible key pixels agree with the fraction (x the part's pixels rendered alone)
    assert demo.key_visibility > 0.8 and 0 < demo.key_pixels < 128 * 96
    with pytest.raises(ValueError, match="cannot reach v\\*_demo"):
        record_demo_view(task, ts, states[flags.index(False)], calib, renderer, aloha.wrist_camera(64, 48))


def test_viewer_data_of_a_plan(mug, mug_plan, tmp_path):
    """The viewer folder of a real plan (``viewer.plan``): every stage's cameras, written and read back, and
    the stored Gaussians placed by the stored alignment render the refined view as the pipeline did."""
    from obact_jax.viewer import load_viewer_data
    from obact_jax.viewer.plan import robot_pose, save_plan_views
    from obact_jax.viewer.scene import render_camera

    task, ts, _, _ = mug
    demo, state, _, plan = mug_plan
    save_plan_views(tmp_path, plan, demo, title="mug", robot=robot_pose(ts.scene, ts.scene.home_qpos()),
                    demo_truth=state.T_world_obj @ task.demo_view(state.demo_mirror))
    data, g = load_viewer_data(tmp_path)
    roles = [c.role for c in data.cameras]
    assert roles.count("exploration") == 6 and roles.count("candidate") == plan.candidates.count
    assert {"initial", "refined", "reached", "demo_truth"} <= set(roles)
    cands = data.of_role("candidate")
    assert sum(c.feasible for c in cands) == plan.candidates.num_feasible
    assert all((c.score is not None) == c.feasible for c in cands)
    reached = data.of_role("reached")[0]
    np.testing.assert_allclose(reached.T_world_cam, plan.reached.T_world_cam_reported, atol=1e-9)
    assert g.num_gaussians == plan.fit.gaussians.num_gaussians
    refined = data.of_role("refined")[0]
    ours = render_camera(data, g, refined)
    theirs = plan.refinement.renders["refined"][0]
    assert ours.shape == theirs.shape
    assert float(np.abs(ours - theirs).mean()) < 0.01
