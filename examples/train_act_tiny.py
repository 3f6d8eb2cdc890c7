"""Behaviour cloning with camera-frame actions (paper III-D, eq. 6): record, train a tiny ACT, run it.

One scripted Pick Mug demonstration seen by the observer's wrist camera -> an ACT dataset whose proprio and
actions are the actor's end-effector poses in the observer camera frame (eq. 6) -> a few training steps of a
CPU-sized ACT -> the policy's action chunks combined by temporal ensembling, as at execution time.

    python examples/train_act_tiny.py
"""

import numpy as np

from obact_jax.geometry import host
from obact_jax.imitation import ChunkDataset, Episode, TrainConfig, encode_poses, ensemble_init, policy_step
from obact_jax.imitation import temporal_ensemble, tiny_config, train_act
from obact_jax.sim import aloha
from obact_jax.sim.tasks import TaskConfig, get_task
from obact_jax.sim.tasks.episode import record_episode


def to_act_episode(rec) -> Episode:
    """Observer RGB + eq. 6 pose vectors: proprio[t] is the gripper pose now, action[t] the one at t + 1."""
    arm = aloha.ARMS.index(rec.actor)
    # any common frame works for eq. 6; the world frame stands in for the actor base here
    vec, _ = encode_poses("camera", host.to_se3(rec.ee_world[:, arm]), rec.action[:, 6], host.to_se3(rec.T_world_cam))
    vec = np.asarray(vec)
    return Episode(rec.rgb[:, None], vec, np.concatenate([vec[1:], vec[-1:]]), camera_names=("observer",))


def main():
    rec = record_episode(get_task("pick_mug"), 1, TaskConfig(max_yaw_deg=45.0), width=64, height=48, stride=5)
    ds = ChunkDataset([to_act_episode(rec)], chunk_size=8)
    print(f"recorded {len(rec.t)} frames (success {rec.success}); {len(ds.sample_frame)} training samples")

    cfg = tiny_config(image_height=48, image_width=64, state_dim=10, action_dim=10)
    result = train_act(cfg, TrainConfig(lr=1e-3, lr_backbone=1e-3, batch_size=4, num_steps=20, eval_every=10), ds,
                       progress=False)
    print("training loss:", [round(h["train_loss"], 3) for h in result.history])

    ens = ensemble_init(cfg.chunk_size, cfg.action_dim)
    ep = to_act_episode(rec)
    for t in range(3):  # query every step, execute the ensembled action
        chunk = policy_step(result.params, cfg, ds.stats, ep.images[t:t + 1], ep.proprio[t:t + 1])[0]
        action, ens = temporal_ensemble(ens, chunk)
        print(f"step {t}: ensembled action xyz {np.round(np.asarray(action[:3]), 3)} "
              f"(target {np.round(ep.action[t, :3], 3)})")


if __name__ == "__main__":
    main()
