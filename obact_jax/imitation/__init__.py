"""The actor (paper section III-D), both methods:

* **trajectory transfer (TT)**: carry one demonstration's end-effector trajectory to the test scene through
  the frame chain of eqs. (2)-(6) (:mod:`.transfer`), given the relative object pose from
  ``obact_jax.vision.relative_object_pose``;
* **behaviour cloning (BC)**: ACT trained on eq. (6) camera-frame actions (:mod:`.act`, :mod:`.train`,
  :mod:`.dataset`, :mod:`.frames`; the robot-frame ablation of Table II is ``ACTConfig.action_frame``).

    from obact_jax.imitation import trajectory_to_camera, transfer_trajectory_ambidextrous   # TT
    from obact_jax.imitation import ACTConfig, ChunkDataset, TrainConfig, train_act, policy_step   # BC
    from obact_jax.imitation import act_preset, load_dataset_dir, train_bc   # obact train
"""

from obact_jax.imitation.act import (
    ACTConfig,
    ACTOutput,
    ChunkState,
    EnsembleState,
    act_apply,
    act_init,
    act_loss,
    chunk_execute,
    chunk_init,
    chunk_needs_query,
    ensemble_init,
    kl_divergence,
    masked_l1,
    param_count,
    policy_step,
    temporal_ensemble,
    tiny_config,
)
from obact_jax.imitation.backbone import load_resnet18_npz
from obact_jax.imitation.bc_train import TrainRecord, load_dataset_dir, read_train_record, train_bc
from obact_jax.imitation.checkpoint import load_checkpoint, save_checkpoint
from obact_jax.imitation.dataset import (
    ChunkDataset,
    Episode,
    NormStats,
    compute_norm_stats,
    load_episode_hdf5,
    load_episode_npz,
    save_episode_hdf5,
    save_episode_npz,
    split_episodes,
)
from obact_jax.imitation.frames import POSE_ACTION_DIM, decode_actions, encode_poses, episode_in_frame
from obact_jax.imitation.presets import PRESETS, act_preset, train_preset
from obact_jax.imitation.train import TrainConfig, TrainResult, data_mesh, make_train_step, train_act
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

__all__ = [
    "ACTConfig", "ACTOutput", "ChunkState", "EnsembleState", "act_apply", "act_init", "act_loss",
    "chunk_execute", "chunk_init", "chunk_needs_query", "ensemble_init", "kl_divergence", "masked_l1",
    "param_count", "policy_step", "temporal_ensemble", "tiny_config", "load_resnet18_npz",
    "load_checkpoint", "save_checkpoint", "ChunkDataset", "Episode", "NormStats", "compute_norm_stats",
    "load_episode_hdf5", "load_episode_npz", "save_episode_hdf5", "save_episode_npz", "split_episodes",
    "POSE_ACTION_DIM", "decode_actions", "encode_poses", "episode_in_frame", "TrainConfig", "TrainResult",
    "data_mesh", "make_train_step", "train_act", "PRESETS", "act_preset", "train_preset",
    "TrainRecord", "load_dataset_dir", "read_train_record", "train_bc",
    # trajectory transfer
    "apply_displacement", "camera_in_actor_base", "camera_in_base", "displacement_to_actor_base",
    "object_displacement_in_base", "trajectory_from_camera", "trajectory_to_camera", "transfer_in_camera",
    "transfer_trajectory", "transfer_trajectory_ambidextrous",
]
