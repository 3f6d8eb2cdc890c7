"""Where the AV BC dataset's views and the active-vision loop's test views sit around v*_demo (Pick Mug), as
four numbers each (truth, for the diagnosis only): the optical axis's angle to v*_demo's, the aim (cm between
v*_demo's target point and the view's optical ray), the roll about the axis and the distance change.

    .venv/bin/python benchmarks/measured/2026-12-18/bc_fair_v2/view_spread.py > view_spread.txt

Reads results/bc_data/pick_mug_av (the dataset's sidecars) and the TT grid's view cache
(results/in_progress/eval_tt_fair_v2/views, or its slim copy beside the grid's committed store: one AV entry
per scene that reached an AV view).
"""
import json, glob, numpy as np, statistics as st
from obact_jax.sim.tasks import get_task
from obact_jax._io import load_npz
from obact_jax.evaluate.plan_cache import _unpack
task = get_task('pick_mug')
def decomp(V, D):
    # V, D: T_obj_cam (OpenCV: z forward, y down). target: point on D's axis closest to the object origin
    zd, od = D[:3, 2], D[:3, 3]
    t = od + zd * np.dot(-od, zd)
    zv, ov = V[:3, 2], V[:3, 3]
    axis = np.degrees(np.arccos(np.clip(zv @ zd, -1, 1)))
    # aim: distance from the target to V's optical ray
    w = t - ov; aim = np.linalg.norm(w - zv * (w @ zv))
    # roll: angle between the x axes after rotating V's z onto D's z
    R = V[:3, :3]; Rd = D[:3, :3]
    Rrel = Rd.T @ R
    roll = np.degrees(np.arctan2(Rrel[1, 0], Rrel[0, 0]))
    dist = np.linalg.norm(t - ov) - np.linalg.norm(t - od)
    return axis, aim * 100, roll, dist * 100
def summary(name, rows):
    a = np.array(rows)
    print(name, len(a), 'median |axis| deg %.1f, aim cm %.1f, |roll| deg %.1f, |dist| cm %.1f' % tuple(np.median(np.abs(a), 0)),
          '| q90 %.1f %.1f %.1f %.1f' % tuple(np.quantile(np.abs(a), 0.9, 0)))
ds = []
for f in sorted(glob.glob('results/bc_data/pick_mug_av/episode_*.json')):
    d = json.load(open(f)); ds.append(decomp(np.array(d['view']), np.asarray(task.demo_view(d['mirror']))))
summary('dataset views', ds)
te = []; seen = set()
for p in sorted(glob.glob('results/in_progress/eval_tt_fair_v2/views/pick_mug/*.npz')):
    arrays = load_npz(p, 'x')
    k, e = _unpack(p, arrays)
    if k['camera_mode'] != 'av' or e.view.get('test_view') != 'av' or (k['scene'], k['seed']) in seen: continue
    seen.add((k['scene'], k['seed']))
    state = None
    V = np.linalg.inv(e.T_world_obj) @ np.asarray(arrays['test_T_world_cam_true'])  # in slim entries too
    # which mirror: the nearer of the two demo views
    cands = [np.asarray(task.demo_view(m)) for m in (False, True)]
    D = min(cands, key=lambda D: np.linalg.norm(D[:3, 3] - V[:3, 3]))
    te.append(decomp(V, D))
summary('AV test views', te)
