"""Trajectory transfer: relative object pose from lifted matches, and the eqs. (2)-(5) frame chain."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from obact_jax.geometry import SE3, SO3, Camera, project, rotation_angle
from obact_jax.imitation.transfer import (
    apply_displacement,
    camera_in_actor_base,
    camera_in_base,
    displacement_to_actor_base,
    object_displacement_in_base,
    trajectory_from_camera,
    trajectory_to_camera,
    transfer_in_camera,
    transfer_trajectory,
    transfer_trajectory_ambidextrous,
)
from obact_jax.vision import Matches, RelativePose, lift_matches, relative_object_pose, sample_depth

CAM = Camera.d405(320, 240)
FAST = dict(num_hypotheses=128, max_matches=256)  # one compiled program shared by most tests


def random_se3(rng, batch=(), trans=0.3, rot=np.pi):
    axis = rng.normal(size=(*batch, 3))
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    ang = rng.uniform(-rot, rot, size=(*batch, 1))
    return SE3.from_rotation_translation(SO3.exp(jnp.asarray(axis * ang, jnp.float32)),
                                         jnp.asarray(rng.uniform(-trans, trans, (*batch, 3)), jnp.float32))


def pose_err(a: SE3, b: SE3):
    dt = float(jnp.max(jnp.linalg.norm(a.translation() - b.translation(), axis=-1)))
    dr = float(jnp.max(rotation_angle(a.rotation().inverse() @ b.rotation())))
    return dt, dr


# --------------------------------------------------------------------------- synthetic correspondences
def synthetic_scene(rng, n=150, n_outliers=40, n_bad_depth=10):
    """Matched pixels with sparse depth images in which each match's pixel holds its exact z.

    Object points live in the demo camera at 0.25-0.45 m; the test camera sees them after a
    known displacement Delta (demo camera -> test camera). Returns (matches, depth_d, depth_t, delta,
    inlier_truth)."""
    delta = SE3.from_rotation_translation(SO3.exp(jnp.array([0.05, -0.2, 0.1])), jnp.array([0.03, -0.02, 0.04]))
    used_d, used_t = set(), set()
    uv_d, uv_t, z_d, z_t = [], [], [], []
    while len(uv_d) < n:
        # a pixel centre in the demo image (so nearest lookup is exact), a random depth
        c, r = int(rng.integers(40, 280)), int(rng.integers(30, 210))
        z = float(rng.uniform(0.25, 0.45))
        p_d = np.asarray(jnp.stack([(c + 0.5 - CAM.cx) / CAM.fx * z, (r + 0.5 - CAM.cy) / CAM.fy * z, z]))
        p_t = np.asarray(delta.apply(jnp.asarray(p_d, jnp.float32)))
        uv, zt, front = project(CAM, jnp.asarray(p_t))
        uv = np.asarray(uv)
        ct, rt = int(np.floor(uv[0])), int(np.floor(uv[1]))
        if not (bool(front) and 0 <= ct < 320 and 0 <= rt < 240) or (r, c) in used_d or (rt, ct) in used_t:
            continue
        used_d.add((r, c))
        used_t.add((rt, ct))
        uv_d.append([c + 0.5, r + 0.5])
        uv_t.append(uv)
        z_d.append(z)
        z_t.append(float(zt))
    depth_d = np.zeros((240, 320), np.float32)
    depth_t = np.zeros((240, 320), np.float32)
    for (u, v), z in zip(uv_d, z_d):
        depth_d[int(v), int(u)] = z
    for (u, v), z in zip(uv_t, z_t):
        depth_t[int(np.floor(v)), int(np.floor(u))] = z
    uv_d, uv_t = np.array(uv_d, np.float32), np.array(uv_t, np.float32)
    truth = np.ones(n, bool)
    # outliers: the test pixel is swapped to another match's pixel (valid depth, wrong point)
    out_ids = rng.choice(n, n_outliers, replace=False)
    perm = rng.permutation(out_ids)
    uv_t[out_ids] = uv_t[perm]
    truth[out_ids[out_ids != perm]] = False
    # invalid depth for a few (NaN / 0 readings in the demo depth)
    bad = rng.choice(np.flatnonzero(truth), n_bad_depth, replace=False)
    for i, k in enumerate(bad):
        depth_d[int(uv_d[k, 1]), int(uv_d[k, 0])] = np.nan if i % 2 else 0.0
    truth[bad] = False
    conf = rng.uniform(0.2, 1.0, n).astype(np.float32)
    return Matches.create(uv_d, uv_t, conf), depth_d, depth_t, delta, truth, bad


@pytest.fixture(scope="module")
def scene():
    return synthetic_scene(np.random.default_rng(0))


def test_synthetic_correspondences_recover_displacement_exactly(scene):
    matches, depth_d, depth_t, delta, truth, bad = scene
    res = relative_object_pose(jax.random.PRNGKey(0), matches, depth_d, depth_t, CAM, CAM, **FAST)
    assert isinstance(res, RelativePose) and bool(res.valid)
    dt, dr = pose_err(res.delta_T_cam_obj, delta)
    assert dt < 2e-5 and dr < 1e-4, (dt, dr)
    assert int(res.num_lifted) == len(truth) - len(bad)
    assert int(res.num_inliers) == int(truth.sum())
    # inlier mask (padded to max_matches, confidence-sorted) selects exactly the true inliers
    order = np.argsort(-np.asarray(matches.confidence), kind="stable")
    inl = np.asarray(res.inlier_mask)[: len(truth)]
    np.testing.assert_array_equal(inl, truth[order])
    assert float(res.rmse) < 1e-5


def test_lift_matches_masks_invalid_depth_and_is_exact(scene):
    matches, depth_d, depth_t, delta, truth, bad = scene
    p_d, p_t, mask = lift_matches(matches, jnp.asarray(depth_d), jnp.asarray(depth_t), CAM, CAM)
    assert not np.any(np.asarray(mask)[bad]) and bool(jnp.all(jnp.isfinite(p_d)))
    good = np.asarray(mask) & truth
    np.testing.assert_allclose(np.asarray(delta.apply(p_d))[good], np.asarray(p_t)[good], atol=2e-6)


def test_same_result_under_jit_and_vmap_over_keys(scene):
    matches, depth_d, depth_t, delta, truth, _ = scene
    m = matches.pad(256)

    @jax.jit
    def f(key):
        return relative_object_pose(key, m, depth_d, depth_t, CAM, CAM, max_matches=None, num_hypotheses=128)

    res = jax.vmap(f)(jax.random.split(jax.random.PRNGKey(1), 3))
    assert bool(jnp.all(res.valid))
    for i in range(3):
        dt, dr = pose_err(res.delta_T_cam_obj[i], delta)
        assert dt < 2e-5 and dr < 1e-4


def test_depth_padding_to_the_bucket_changes_no_result(scene):
    """A test image smaller than the capture (the pipeline's work renders) is zero-padded to DEPTH_BUCKET with
    its camera so that every size shares one RANSAC program: the result is that of the unpadded program, and
    other sizes and thresholds compile nothing new."""
    from dataclasses import replace

    from obact_jax.vision import registration as R

    matches, depth_d, depth_t, _, _, _ = scene
    crop, cam_crop = depth_t[:150, :200], replace(CAM, width=200, height=150)  # matches past the crop: no depth
    key = jax.random.PRNGKey(4)
    got = relative_object_pose(key, matches, depth_d, crop, CAM, cam_crop, **FAST)
    m = matches.pad(FAST["max_matches"])
    ref = R._relative_pose_jit(key, m.uv_a, m.uv_b, m.confidence, m.valid, jnp.asarray(depth_d), jnp.asarray(crop),
                               CAM, cam_crop, FAST["num_hypotheses"], 4, 0.005, jnp.int32(6), "nearest", 0.01, 2)
    assert bool(got.valid) and int(got.num_lifted) < int(relative_object_pose(key, matches, depth_d, depth_t, CAM,
                                                                              CAM, **FAST).num_lifted)
    for a, b in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(ref)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # another image size and another inlier threshold reuse the program (roles at 5 mm, registration at 8 mm)
    programs = R._relative_pose_jit._cache_size()
    small, cam_small = depth_t[:96, :128], replace(CAM, width=128, height=96)
    relative_object_pose(key, matches, depth_d, small, CAM, cam_small, inlier_threshold=0.008, **FAST)
    assert R._relative_pose_jit._cache_size() == programs


def test_degenerate_inputs_give_invalid_not_nan(scene):
    matches, depth_d, depth_t, _, _, _ = scene
    key = jax.random.PRNGKey(0)
    few = Matches.create(matches.uv_a[:3], matches.uv_b[:3], matches.confidence[:3])
    cases = [(Matches.empty(0), depth_d, None), (Matches.empty(0), depth_d, 256),  # no matches at all
             (few, depth_d, None), (few, depth_d, 256),  # fewer than a RANSAC sample
             (matches, np.zeros_like(depth_d), 256),  # no depth readings
             (matches, np.full_like(depth_d, np.nan), 256)]
    for m, dd, mm in cases:
        res = relative_object_pose(key, m, dd, depth_t, CAM, CAM, num_hypotheses=128, max_matches=mm)
        assert not bool(res.valid)
        np.testing.assert_allclose(np.asarray(res.delta_T_cam_obj.wxyz_xyz), [1, 0, 0, 0, 0, 0, 0])
        assert bool(jnp.all(jnp.isfinite(res.rmse)))


def test_pure_outliers_are_rejected():
    rng = np.random.default_rng(5)
    uv_a = rng.uniform(0, [320, 240], (200, 2)).astype(np.float32)
    uv_b = rng.uniform(0, [320, 240], (200, 2)).astype(np.float32)
    depth = rng.uniform(0.3, 0.6, (240, 320)).astype(np.float32)
    res = relative_object_pose(jax.random.PRNGKey(2), Matches.create(uv_a, uv_b, np.ones(200)), depth, depth,
                               CAM, CAM, min_inliers=10, **FAST)
    assert not bool(res.valid)


def test_bilinear_depth_sampling():
    rows, cols = np.mgrid[0:240, 0:320]
    ramp = (0.3 + 0.001 * cols + 0.0005 * rows).astype(np.float32)  # linear: bilinear is exact
    uv = jnp.array([[10.3, 20.8], [100.5, 50.5], [200.9, 100.1]])
    z, ok = sample_depth(jnp.asarray(ramp), uv, interpolation="bilinear")
    expect = 0.3 + 0.001 * (uv[:, 0] - 0.5) + 0.0005 * (uv[:, 1] - 0.5)
    assert bool(jnp.all(ok))
    np.testing.assert_allclose(np.asarray(z), np.asarray(expect), atol=1e-6)
    # a depth edge between neighbours, a hole and the border are invalid
    edge = ramp.copy()
    edge[:, 101:] += 0.2
    hole = ramp.copy()
    hole[100, 200] = 0.0
    z2, ok2 = sample_depth(jnp.asarray(edge), jnp.array([[101.0, 50.0]]), interpolation="bilinear")
    z3, ok3 = sample_depth(jnp.asarray(hole), jnp.array([[200.9, 100.1]]), interpolation="bilinear")
    z4, ok4 = sample_depth(jnp.asarray(ramp), jnp.array([[0.2, 5.0]]), interpolation="bilinear")
    assert not bool(ok2[0]) and not bool(ok3[0]) and not bool(ok4[0])
    assert float(z2[0]) == float(z3[0]) == float(z4[0]) == 0.0
    zn, okn = sample_depth(jnp.asarray(ramp), jnp.array([[10.3, 20.8], [-1.0, 5.0]]))
    assert bool(okn[0]) and not bool(okn[1])
    assert float(zn[0]) == pytest.approx(float(ramp[20, 10]))


def test_bad_inputs_raise_naming_argument(scene):
    matches, depth_d, depth_t, _, _, _ = scene
    key = jax.random.PRNGKey(0)
    with pytest.raises(ValueError, match="depth_demo"):
        relative_object_pose(key, matches, depth_d[:-1], depth_t, CAM, CAM)
    with pytest.raises(ValueError, match="depth_test"):
        relative_object_pose(key, matches, depth_d, depth_t.astype(np.int32), CAM, CAM)
    with pytest.raises(ValueError, match="matches"):
        relative_object_pose(key, (matches.uv_a, matches.uv_b), depth_d, depth_t, CAM, CAM)
    with pytest.raises(ValueError, match="inlier_threshold"):
        relative_object_pose(key, matches, depth_d, depth_t, CAM, CAM, inlier_threshold=0.0)
    with pytest.raises(ValueError, match="interpolation"):
        relative_object_pose(key, matches, depth_d, depth_t, CAM, CAM, interpolation="cubic")
    with pytest.raises(ValueError, match="max_matches"):
        relative_object_pose(key, matches, depth_d, depth_t, CAM, CAM, max_matches=2)
    with pytest.raises(ValueError, match="T_O_A"):
        displacement_to_actor_base(SE3.identity(), np.eye(4))


# --------------------------------------------------------------------------- frame chain
def world(rng, T=7):
    """Two arm bases L, R in a world frame W, observer end-effector poses, hand-eyes, an object
    that moves between demo and test, and a grasp trajectory rigid w.r.t. the object."""
    Z = lambda yaw, t: SE3.from_rotation_translation(SO3.exp(jnp.array([0.0, 0.0, yaw])), jnp.array(t))
    g = dict(
        T_W_L=Z(0.02, [-0.469, 0.5, 0.0]) @ random_se3(rng, trans=0.01, rot=0.02),
        T_W_R=Z(np.pi, [0.469, 0.5, 0.0]) @ random_se3(rng, trans=0.01, rot=0.02),
        T_EL_C=random_se3(rng, trans=0.08, rot=0.5), T_ER_C=random_se3(rng, trans=0.08, rot=0.5),
        T_W_obj_d=random_se3(rng, trans=0.2), T_W_obj_t=random_se3(rng, trans=0.2),
        T_obj_E=random_se3(rng, (T,), trans=0.15),
    )
    for arm in "LR":  # observer end-effector poses of each arm at demo and test time
        g[f"T_{arm}_E_d"] = random_se3(rng, trans=0.4)
        g[f"T_{arm}_E_t"] = random_se3(rng, trans=0.4)
    return g


def cam_world(g, arm, when):
    return g[f"T_W_{arm}"] @ g[f"T_{arm}_E_{when}"] @ g[f"T_E{arm}_C"]


def true_delta_C(g, obs_demo, obs_test):
    """Delta ^C T_obj from truth: T_Ct_obj(t) T_Cd_obj(d)^-1."""
    T_Cd_obj = cam_world(g, obs_demo, "d").inverse() @ g["T_W_obj_d"]
    T_Ct_obj = cam_world(g, obs_test, "t").inverse() @ g["T_W_obj_t"]
    return T_Ct_obj @ T_Cd_obj.inverse()


OTHER = {"L": "R", "R": "L"}


@pytest.mark.parametrize("obs", ["L", "R"])
def test_frame_chain_matches_ground_truth_for_both_role_assignments(obs):
    g = world(np.random.default_rng(11 if obs == "L" else 12))
    act = OTHER[obs]
    T_O_A = g[f"T_W_{obs}"].inverse() @ g[f"T_W_{act}"]
    T_A_EA_demo = g[f"T_W_{act}"].inverse() @ g["T_W_obj_d"] @ g["T_obj_E"]
    delta = true_delta_C(g, obs, obs)
    got = transfer_trajectory(g[f"T_{obs}_E_d"], g[f"T_{obs}_E_t"], g[f"T_E{obs}_C"], delta, T_O_A, T_A_EA_demo)
    want = g[f"T_W_{act}"].inverse() @ g["T_W_obj_t"] @ g["T_obj_E"]
    assert got.batch_shape == (7,)
    dt, dr = pose_err(got, want)
    assert dt < 1e-5 and dr < 1e-5, (dt, dr)
    # the step functions compose to the same thing, and the camera-frame route agrees
    d_O = object_displacement_in_base(g[f"T_{obs}_E_d"], g[f"T_{obs}_E_t"], g[f"T_E{obs}_C"], delta)
    want_d_O = g[f"T_W_{obs}"].inverse() @ g["T_W_obj_t"] @ g["T_W_obj_d"].inverse() @ g[f"T_W_{obs}"]
    assert max(pose_err(d_O, want_d_O)) < 1e-5
    d_A = displacement_to_actor_base(d_O, T_O_A)
    assert max(pose_err(apply_displacement(d_A, T_A_EA_demo), want)) < 1e-5
    T_C_EA = trajectory_to_camera(T_A_EA_demo, g[f"T_{obs}_E_d"], g[f"T_E{obs}_C"], T_O_A)
    via_cam = trajectory_from_camera(transfer_in_camera(T_C_EA, delta), g[f"T_{obs}_E_t"], g[f"T_E{obs}_C"], T_O_A)
    assert max(pose_err(via_cam, want)) < 1e-5


def test_ambidextrous_swapped_roles_give_the_same_world_trajectory():
    g = world(np.random.default_rng(3))
    # demo: L observes, R acts; the trajectory is stored in the demo camera frame (eq. 6)
    T_L_R = g["T_W_L"].inverse() @ g["T_W_R"]
    T_R_ER_demo = g["T_W_R"].inverse() @ g["T_W_obj_d"] @ g["T_obj_E"]
    T_C_E_demo = trajectory_to_camera(T_R_ER_demo, g["T_L_E_d"], g["T_EL_C"], T_L_R)
    want_world = g["T_W_obj_t"] @ g["T_obj_E"]
    worlds = {}
    for obs in "LR":  # test: either arm observes, the other acts
        act = OTHER[obs]
        delta = true_delta_C(g, "L", obs)
        T_O_A = g[f"T_W_{obs}"].inverse() @ g[f"T_W_{act}"]
        T_A_EA = transfer_trajectory_ambidextrous(T_C_E_demo, delta, g[f"T_{obs}_E_t"], g[f"T_E{obs}_C"], T_O_A)
        worlds[obs] = g[f"T_W_{act}"] @ T_A_EA
        assert max(pose_err(worlds[obs], want_world)) < 1e-5
    assert max(pose_err(worlds["L"], worlds["R"])) < 1e-5
    # with unchanged roles the camera-frame route equals the eqs. (2)-(5) chain
    chain = transfer_trajectory(g["T_L_E_d"], g["T_L_E_t"], g["T_EL_C"], true_delta_C(g, "L", "L"), T_L_R,
                                T_R_ER_demo)
    assert max(pose_err(g["T_W_R"] @ chain, worlds["L"])) < 1e-5


def test_paper_literal_equations_agree_only_for_a_static_camera():
    """Eqs. (2)-(3) as printed conjugate by the *demo* camera pose; our chain uses the test pose on the left.
    The two agree exactly when the observer camera has not moved, and not otherwise."""
    g = world(np.random.default_rng(4))
    T_O_A = g["T_W_L"].inverse() @ g["T_W_R"]
    T_A_EA_demo = g["T_W_R"].inverse() @ g["T_W_obj_d"] @ g["T_obj_E"]

    def literal(T_O_EO_d, T_EO_C, delta):
        T_O_EO_test = T_O_EO_d @ T_EO_C @ delta @ T_EO_C.inverse()  # eq. (2)
        d_O = T_O_EO_test @ T_O_EO_d.inverse()  # eq. (3)
        d_A = T_O_A.inverse() @ d_O @ T_O_A  # eq. (4), ^O T_A read as the pose of O in A
        return d_A @ T_A_EA_demo  # eq. (5)

    static = dict(g)
    static["T_L_E_t"] = g["T_L_E_d"]
    for gg, same in ((static, True), (g, False)):
        delta = true_delta_C(gg, "L", "L")
        ours = transfer_trajectory(gg["T_L_E_d"], gg["T_L_E_t"], gg["T_EL_C"], delta, T_O_A, T_A_EA_demo)
        lit = literal(gg["T_L_E_d"], gg["T_EL_C"], delta)
        err = max(pose_err(ours, lit))
        assert (err < 1e-5) if same else (err > 1e-2), err


def test_frame_chain_agrees_with_eq6_in_frames_module():
    from obact_jax.imitation import frames

    g = world(np.random.default_rng(8))
    T_O_A = g["T_W_L"].inverse() @ g["T_W_R"]
    traj = random_se3(np.random.default_rng(9), (5,))
    a = trajectory_to_camera(traj, g["T_L_E_d"], g["T_EL_C"], T_O_A)
    # the policy vectors of the camera-frame mode are eq. (6) through T_A_C
    T_A_C = camera_in_actor_base(g["T_L_E_d"], g["T_EL_C"], T_O_A)
    vec, _ = frames.encode_poses("camera", traj, jnp.zeros(5), T_A_C)
    b, _ = frames.split_pose_action(vec)
    assert max(pose_err(a, b)) < 1e-5
    back = trajectory_from_camera(a, g["T_L_E_d"], g["T_EL_C"], T_O_A)
    assert max(pose_err(back, traj)) < 1e-5


def test_chain_is_jittable_and_vmappable():
    g = world(np.random.default_rng(6))
    T_O_A = g["T_W_L"].inverse() @ g["T_W_R"]
    T_A_EA = g["T_W_R"].inverse() @ g["T_W_obj_d"] @ g["T_obj_E"]
    deltas = random_se3(np.random.default_rng(7), (4,), trans=0.05, rot=0.3)
    f = jax.jit(jax.vmap(transfer_trajectory, in_axes=(None, None, None, 0, None, None)))
    out = f(g["T_L_E_d"], g["T_L_E_t"], g["T_EL_C"], deltas, T_O_A, T_A_EA)
    assert out.batch_shape == (4, 7)
    for i in range(4):
        ref = transfer_trajectory(g["T_L_E_d"], g["T_L_E_t"], g["T_EL_C"], deltas[i], T_O_A, T_A_EA)
        assert max(pose_err(out[i], ref)) < 1e-5
    assert camera_in_base(g["T_L_E_d"], g["T_EL_C"]).batch_shape == ()
