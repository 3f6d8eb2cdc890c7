"""obact_jax: Observer-Actor active-vision imitation learning with sparse-view Gaussian Splatting, in JAX.

    import obact_jax as ob
    out = ob.splat.render(gaussians, camera, T_cam_world)   # loads splat (and JAX), not MuJoCo

Every subpackage is loaded on first attribute access, so the core (geometry, optim, splat, vision) never
pulls in MuJoCo; ``sim``, ``robot``, ``active`` and ``evaluate`` do.

=====================  =====================================  ==============================================
paper                  what                                   entry point
=====================  =====================================  ==============================================
III-B                  exploration views                      ``from obact_jax.active import explore``
III-B                  observer / actor roles                 ``from obact_jax.active import exploration_roles``
III-B                  sparse-view 3DGS reconstruction        ``from obact_jax.splat import fit_gaussians``
III-C                  score candidate views                  ``from obact_jax.active import score_candidates``
III-C                  eq. 7 gradient view refinement         ``from obact_jax.active import refine_views``
III-C                  the whole view-planning loop           ``from obact_jax.active import plan_view``
III-D                  trajectory transfer (eqs. 2-6)         ``from obact_jax.imitation import transfer_trajectory_ambidextrous``
III-D                  ACT behaviour cloning                  ``from obact_jax.imitation import train_act``
Table I                one trajectory-transfer episode        ``from obact_jax.evaluate import tt_episode``
Table I                the evaluation grid                    ``obact eval`` (command line)
=====================  =====================================  ==============================================

Subpackages:
    geometry   SO3/SE3/Sim3, pinhole cameras, Umeyama/Kabsch/RANSAC, ICP, host-side NumPy pose maths
    optim      pure-JAX optimisers (init/update pairs) and an SE(3) manifold step
    compilation  a persistent XLA compilation cache in the user's cache directory (``obact`` turns it on)
    executor   where a long run's batches execute: this process or Ray workers (``--executor ray``)
    splat      3D Gaussian Splatting: tiled rasteriser, sparse-view RGB-D fit, .ply files
    vision     matchers, feature pyramids, masks, relative object pose from matches
    sim        MuJoCo ALOHA scene, tasks, kinematics, IK, motion planning, sensor and calibration noise
    robot      the robot-facing layer the method drives: capture, camera IK, planning, moving the observer
    active     the active-vision method: exploration, roles, candidates, scoring, refinement, plan_view
    imitation  the actor: trajectory transfer and ACT behaviour cloning
    evaluate   Table I episodes, the evaluation grid, statistics, tables and charts
    viewer     see a run: its on-disk viewer data (views.json, scene.ply) and ``obact view``, a viser browser viewer
    kernels    accelerator kernels behind the splat backend switch (installed as ``obact_jax.kernels``)
"""

import importlib

__version__ = "0.1.0"

_SUBPACKAGES = ("geometry", "optim", "compilation", "executor", "splat", "vision", "sim", "robot", "active",
                "imitation", "evaluate", "viewer", "kernels")

__all__ = ["__version__", *_SUBPACKAGES]


def __getattr__(name: str):
    # PEP 562: import a subpackage the first time it is touched; the import binds it on this module, so
    # this runs once per subpackage.
    if name in _SUBPACKAGES:
        return importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted({*globals(), *_SUBPACKAGES})
