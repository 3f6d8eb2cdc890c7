r"""Trajectory transfer (§III-D "AV Trajectory Transfer"): relative object pose and the frame chain.

Two parts, both pure functions that compose with jit/vmap:

1. ``obact_jax.vision.relative_object_pose`` (in vision: view planning uses it too): matches
   between the demonstration image and the test image (``uv_a`` = demo, ``uv_b`` = test) are
   lifted to 3-D with each image's depth and intrinsics and aligned with ``procrustes_ransac``.
   The result is
   :math:`\Delta{}^C T_{obj}`: the rigid motion that maps object points expressed in the
   *demo* camera frame to the same object points expressed in the *test* camera frame,
   ``p_Ctest = delta_C_T_obj @ p_Cdemo``, i.e.
   ``delta_C_T_obj = T_Ctest_obj(test) @ inverse(T_Cdemo_obj(demo))``.

2. The frame chain of eqs. (2)-(5) that carries the demonstration's actor end-effector
   trajectory to the test scene.  Derivation (poses ``T_a_b`` map b -> a):

   * the object in the observer base at demo and test:
     ``T_O_obj(d) = T_O_C(d) T_C_obj(d)`` and ``T_O_obj(t) = T_O_C(t) T_C_obj(t)``, with
     ``T_O_C = T_O_EO @ T_EO_C`` (forward kinematics of the observer, then hand-eye);
   * the object displacement in O:
     ``Delta^O = T_O_obj(t) T_O_obj(d)^-1 = T_O_C(t) Delta^C T_C_O(d)``            (eqs. 2-3)
   * the same displacement in the actor base: ``Delta^A = T_A_O Delta^O T_O_A``      (eq. 4)
   * a grasp rigid with respect to the object gives
     ``T_A_EA(t) = T_A_obj(t) T_obj_EA = Delta^A T_A_EA(d)``                         (eq. 5)

   How this maps to the printed equations: eq. (2) forms a "virtual" observer pose
   ``T_O_EO(d) T_EO_C Delta^C T_C_EO`` and eq. (3) right-multiplies by ``T_EO_O(demo)``;
   together ``T_O_C(d) Delta^C T_C_O(d)``.  That is our ``Delta^O`` only when the camera
   does not move between demonstration and test (``T_O_C(t) = T_O_C(d)``), or if Delta^C
   is read as the displacement expressed in the *demo* camera frame,
   ``T_Cd_Ct Delta^C``.  With active vision the camera does move and the pose estimate
   from the two images is ``Delta^C`` as defined above, so we put the camera pose at the
   test view on the left.  Eq. (4)
   is printed as ``^O T_A Delta^O ^A T_O``; a displacement expressed in O is carried into
   A by conjugation with ``T_A_O`` on the left, so we read it as
   ``T_A_O Delta^O T_O_A`` (the printed order equals ours with ``^O T_A`` read as the
   pose of O in A).  Eq. (5) is used as printed.

3. Ambidextrous inference (the idea of eq. 6): express the demonstration trajectory in
   the observer camera frame at demo time, ``T_C_EA(d) = T_C_O(d) T_O_A T_A_EA(d)``.
   The object-relative motion then transfers as ``T_C_EA(t) = Delta^C T_C_EA(d)`` in the
   test camera frame, and ``T_A'_EA(t) = T_A'_O' T_O'_C(t) T_C_EA(t)`` re-expresses it for
   whichever arm acts at test (O', A' may be the other way round from the demo).  With
   the same roles this equals the eqs. (2)-(5) chain exactly.

Use the poses the robot *believes* (encoders, hand-eye calibration, base-to-base
calibration), never simulator truth.
"""

from __future__ import annotations

from obact_jax.geometry.se3 import SE3

__all__ = ["camera_in_base", "camera_in_actor_base", "object_displacement_in_base", "displacement_to_actor_base",
           "apply_displacement", "transfer_trajectory", "trajectory_to_camera", "trajectory_from_camera",
           "transfer_in_camera", "transfer_trajectory_ambidextrous"]


# --------------------------------------------------------------------------- frame chain
def _as_se3(name: str, x) -> SE3:
    if not isinstance(x, SE3):
        raise ValueError(f"{name} must be an SE3, got {type(x).__name__}")
    return x


def camera_in_base(T_O_EO: SE3, T_EO_C: SE3) -> SE3:
    """Camera pose in the observer base, ``T_O_C = T_O_EO @ T_EO_C``. Batch shapes broadcast."""
    return _as_se3("T_O_EO", T_O_EO) @ _as_se3("T_EO_C", T_EO_C)


def camera_in_actor_base(T_O_EO: SE3, T_EO_C: SE3, T_O_A: SE3) -> SE3:
    """Camera pose in the actor base, ``T_A_C = T_A_O T_O_EO T_EO_C`` (the ``T_A_C`` that
    ``imitation.frames.encode_poses`` takes; eq. (6) is ``T_C_EA = T_A_C^-1 T_A_EA``). Batch shapes broadcast."""
    return _as_se3("T_O_A", T_O_A).inverse() @ camera_in_base(T_O_EO, T_EO_C)


def object_displacement_in_base(T_O_EO_demo: SE3, T_O_EO_test: SE3, T_EO_C: SE3, delta_C_T_obj: SE3) -> SE3:
    """Eqs. (2)-(3), corrected for a moving camera: ``Delta^O = T_O_C(t) Delta^C T_C_O(d)``.

    All arguments SE3 (...,); returns Delta ^O T_obj (...,), which maps object points at
    demo time (in O) to the same points at test time (in O).
    """
    T_O_C_demo = camera_in_base(T_O_EO_demo, T_EO_C)
    T_O_C_test = camera_in_base(T_O_EO_test, T_EO_C)
    return T_O_C_test @ _as_se3("delta_C_T_obj", delta_C_T_obj) @ T_O_C_demo.inverse()


def displacement_to_actor_base(delta_O_T_obj: SE3, T_O_A: SE3) -> SE3:
    """Eq. (4): ``Delta^A = T_A_O Delta^O T_O_A`` (the displacement expressed in the actor base)."""
    T_O_A = _as_se3("T_O_A", T_O_A)
    return T_O_A.inverse() @ _as_se3("delta_O_T_obj", delta_O_T_obj) @ T_O_A


def apply_displacement(delta_T: SE3, T_demo: SE3) -> SE3:
    """Eq. (5): ``T(test) = Delta T(demo)`` for a trajectory T_demo (T,) (any frame, as long as
    the displacement is expressed in the same frame). Returns (T,)."""
    return _as_se3("delta_T", delta_T) @ _as_se3("T_demo", T_demo)


def transfer_trajectory(T_O_EO_demo: SE3, T_O_EO_test: SE3, T_EO_C: SE3, delta_C_T_obj: SE3, T_O_A: SE3,
                        T_A_EA_demo: SE3) -> SE3:
    """The full chain of eqs. (2)-(5), observer/actor roles as in the demonstration.

    T_O_EO_demo, T_O_EO_test: observer end-effector in its base at the demo / test view (());
    T_EO_C: hand-eye (()); delta_C_T_obj: Delta ^C T_obj (()); T_O_A: actor base in the
    observer base (()); T_A_EA_demo: demo actor trajectory in the actor base (T,).
    Returns T_A_EA_test (T,).
    """
    delta_O = object_displacement_in_base(T_O_EO_demo, T_O_EO_test, T_EO_C, delta_C_T_obj)
    return apply_displacement(displacement_to_actor_base(delta_O, T_O_A), T_A_EA_demo)


# --------------------------------------------------------------------------- camera-frame form (eq. 6 idea)
def trajectory_to_camera(T_A_EA: SE3, T_O_EO: SE3, T_EO_C: SE3, T_O_A: SE3) -> SE3:
    """Eq. (6): ``T_C_EA = T_C_EO T_EO_O T_O_A T_A_EA``: actor end-effector poses (T,) in the
    observer camera frame (the observer at T_O_EO, ()). Returns (T,)."""
    T_O_C = camera_in_base(T_O_EO, T_EO_C)
    return T_O_C.inverse() @ _as_se3("T_O_A", T_O_A) @ _as_se3("T_A_EA", T_A_EA)


def trajectory_from_camera(T_C_EA: SE3, T_O_EO: SE3, T_EO_C: SE3, T_O_A: SE3) -> SE3:
    """Inverse of eq. (6): ``T_A_EA = T_A_O T_O_EO T_EO_C T_C_EA`` (T,) for the arm whose base
    is A, with the camera on the other arm (base O, end-effector at T_O_EO)."""
    T_O_C = camera_in_base(T_O_EO, T_EO_C)
    return _as_se3("T_O_A", T_O_A).inverse() @ T_O_C @ _as_se3("T_C_EA", T_C_EA)


def transfer_in_camera(T_C_EA_demo: SE3, delta_C_T_obj: SE3) -> SE3:
    """Object-relative transfer in the camera frame: ``T_C_EA(t) = Delta^C T_C_EA(d)`` (T,).

    ``T_C_EA_demo`` is in the demo camera frame; the result is in the test camera frame."""
    return _as_se3("delta_C_T_obj", delta_C_T_obj) @ _as_se3("T_C_EA_demo", T_C_EA_demo)


def transfer_trajectory_ambidextrous(T_C_EA_demo: SE3, delta_C_T_obj: SE3, T_O_EO_test: SE3, T_EO_C_test: SE3,
                                     T_O_A_test: SE3) -> SE3:
    """Ambidextrous inference: a camera-frame demo trajectory to the *test* actor's base.

    T_C_EA_demo: (T,) from :func:`trajectory_to_camera` at demo time (whichever arm acted);
    delta_C_T_obj: Delta ^C T_obj between the demo and test images; T_O_EO_test,
    T_EO_C_test, T_O_A_test: the test-time observer's end-effector pose, hand-eye and the
    test actor's base in the test observer's base (roles may be swapped w.r.t. the demo).
    Returns T_A_EA_test (T,) in the test actor's base.
    """
    return trajectory_from_camera(transfer_in_camera(T_C_EA_demo, delta_C_T_obj), T_O_EO_test, T_EO_C_test,
                                  T_O_A_test)
