"""Imitation learning (paper section III-D): ACT behaviour cloning with camera-frame actions.

    from obact_jax.imitation import ACTConfig, act_init, policy_step, train_act, TrainConfig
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
from obact_jax.imitation.frames import (
    POSE_ACTION_DIM,
    actor_to_camera,
    camera_in_actor_base,
    camera_to_actor,
    decode_actions,
    encode_poses,
)
from obact_jax.imitation.train import TrainConfig, TrainResult, make_train_step, train_act

__all__ = [
    "ACTConfig", "ACTOutput", "ChunkState", "EnsembleState", "act_apply", "act_init", "act_loss",
    "chunk_execute", "chunk_init", "chunk_needs_query", "ensemble_init", "kl_divergence", "masked_l1",
    "param_count", "policy_step", "temporal_ensemble", "tiny_config", "load_resnet18_npz",
    "load_checkpoint", "save_checkpoint", "ChunkDataset", "Episode", "NormStats", "compute_norm_stats",
    "load_episode_hdf5", "load_episode_npz", "save_episode_hdf5", "save_episode_npz", "split_episodes",
    "POSE_ACTION_DIM", "actor_to_camera", "camera_in_actor_base", "camera_to_actor", "decode_actions",
    "encode_poses", "TrainConfig", "TrainResult", "make_train_step", "train_act",
]
