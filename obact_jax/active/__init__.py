"""Active vision (§III-B/C): exploration, role assignment, reconstruction, candidate views, scoring,
gradient view refinement, moving the observer.  The robot side (capture, camera IK, driving the arms,
``Observation``) is ``obact_jax.robot``.  The whole loop is ``plan_view`` (pipeline.py: one function per
stage, each returning a frozen record that ``ViewPlan`` composes); the pieces:

    cands = filter_feasible(hemisphere_candidates(centre), feasible_fn)     # static (B,) + mask
    sc = score_candidates(gaussians, camera, cands, demo_rgb, demo_mask)   # match score per view
    res = refine_views(gaussians, camera, cands.T_world_cam[sc.top_k(4)], demo_rgb, demo_mask,
                       grip_mask, feasible_fn=feasible_fn)                # eq. 7, multi-start
    res.pose, res.valid
"""

from obact_jax.active.explore import Exploration, explore
from obact_jax.active.heldout import HeldoutMetrics, heldout_metrics
from obact_jax.active.images import Window
from obact_jax.active.pipeline import (DemoWindow, Initialisation, PipelineConfig, Reached, Reconstruction, Refinement,
                                       ViewPlan, plan_view)
from obact_jax.active.candidates import CandidateConfig, Candidates, FeasibleFn, filter_feasible, hemisphere_candidates
from obact_jax.active.refine import DemoTarget, LossTerms, RefineConfig, RefineResult, demo_target, refine_views, view_loss
from obact_jax.active.roles import (DemoLocation, RoleAssignment, assign_roles, exploration_roles, locate_demo_view,
                                    reassign_by_location)
from obact_jax.active.score import (
    INFEASIBLE_SCORE,
    CandidateRenders,
    CandidateScores,
    render_candidates,
    score_candidates,
)

__all__ = [
    "plan_view", "PipelineConfig", "ViewPlan", "explore", "Exploration",
    "Reconstruction", "HeldoutMetrics", "heldout_metrics", "DemoWindow", "Initialisation", "Refinement", "Reached",
    "Window",
    "CandidateConfig", "Candidates", "FeasibleFn", "hemisphere_candidates", "filter_feasible",
    "CandidateRenders", "CandidateScores", "render_candidates", "score_candidates", "INFEASIBLE_SCORE",
    "RefineConfig", "RefineResult", "LossTerms", "DemoTarget", "demo_target", "view_loss", "refine_views",
    "RoleAssignment", "assign_roles", "exploration_roles", "DemoLocation", "locate_demo_view", "reassign_by_location",
]
