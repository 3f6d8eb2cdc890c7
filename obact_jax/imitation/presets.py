"""The named ACT configurations of ``obact train --config``: model and optimiser settings, in one place.

``act_preset(name, image_hw, policy_hz, frame)`` and ``train_preset(name)`` give the pair for a name of
``PRESETS``:

* **default**: ACT's model (``ACTConfig()``'s defaults: ResNet-18, hidden 512, feed-forward 3200, 8 heads,
  4 encoder / 7 decoder / 4 CVAE layers, latent 32, dropout 0.1, KL weight 10) and optimiser (AdamW, lr and
  backbone lr 1e-5, weight decay 1e-4, batch 8), for the GPU machine.  100k steps as LeRobot's ACT.
* **small**: a policy that trains on a 2-core CPU in minutes: a four-layer stride-2 CNN (16, 32, 64, 128
  channels; a 96 x 128 image becomes 6 x 8 = 48 tokens), hidden 128, feed-forward 512, 4 heads, 2 encoder,
  1 decoder and 1 CVAE layer (ACT's own decoder feeds its head from its first layer, so one layer is what
  ACT effectively trains), dropout 0.1 and KL weight 10 as ACT, lr 1e-4 (the CNN and transformer start
  from scratch; ACT's 1e-5 fine-tunes a pretrained ResNet), 100 warm-up steps, 3000 steps at batch 8.
  About 1.0 M parameters.  Measured on the shared 2-core CPU at batch 8, 96 x 128: about 100-130 ms a step
  (the CNN's backward pass is half of it; channels (32, 64, 128, 128) took about 155 ms), and the step's
  compile takes 20-40 s (half of it the dropout masks' random bits).

**Chunk length.** ACT's chunk of 100 actions spans 2 s at ALOHA's 50 Hz.  Our policy runs every ``stride``
control steps (the dataset's ``policy_hz``, 10 Hz by default), so both presets take the chunk that spans the
same 2 s at the dataset's rate: ``chunk_steps(policy_hz) = round(2 s * policy_hz)``, 20 at 10 Hz.  Keeping
ACT's 100 at 10 Hz would ask for 10 s of future, most of a whole demonstration, and pad the end of every
chunk but the earliest.

The image size always comes from the dataset (``DatasetInfo.height``, ``width``): the policy sees the frames
it was trained on.
"""

from __future__ import annotations

from obact_jax.imitation.act import ACTConfig
from obact_jax.imitation.frames import FRAMES, POSE_ACTION_DIM
from obact_jax.imitation.train import TrainConfig

PRESETS = ("default", "small")
CHUNK_SECONDS = 2.0  # ACT: 100 actions at 50 Hz

_SMALL_MODEL = dict(backbone="small_cnn", small_channels=(16, 32, 64, 128), hidden_dim=128, ff_dim=512,
                    num_heads=4, enc_layers=2, dec_layers=1, cvae_enc_layers=1, latent_dim=32, dropout=0.1,
                    kl_weight=10.0)
_TRAIN = {
    "default": dict(lr=1e-5, lr_backbone=1e-5, weight_decay=1e-4, clip_norm=10.0, warmup_steps=0, batch_size=8,
                    num_steps=100_000, eval_every=2000),
    "small": dict(lr=1e-4, lr_backbone=1e-4, weight_decay=1e-4, clip_norm=10.0, warmup_steps=100, batch_size=8,
                  num_steps=3000, eval_every=250),
}


def _check_name(name: str) -> None:
    if name not in PRESETS:
        raise ValueError(f"preset name must be one of {PRESETS}, got {name!r}")


def chunk_steps(policy_hz: float, seconds: float = CHUNK_SECONDS) -> int:
    """Actions per chunk spanning ``seconds`` at ``policy_hz`` (at least 1): 20 at 10 Hz."""
    if not policy_hz > 0:
        raise ValueError(f"policy_hz must be > 0, got {policy_hz!r}")
    return max(1, int(round(seconds * float(policy_hz))))


def act_preset(name: str, image_hw: tuple[int, int], policy_hz: float, frame: str = "camera",
               state_dim: int = POSE_ACTION_DIM, action_dim: int = POSE_ACTION_DIM, **overrides) -> ACTConfig:
    """The ACTConfig of preset ``name`` for images ``image_hw = (H, W)`` at ``policy_hz`` policy steps per
    second, proprio (state_dim,) and actions (action_dim,) in ``frame`` ('camera' | 'robot': the robot
    frame adds the camera-pose input).  ``overrides``: any other ACTConfig field."""
    _check_name(name)
    if frame not in FRAMES:
        raise ValueError(f"frame must be one of {FRAMES}, got {frame!r}")
    h, w = (int(v) for v in image_hw)
    base = dict(_SMALL_MODEL) if name == "small" else {}
    base.update(chunk_size=chunk_steps(policy_hz), image_height=h, image_width=w, state_dim=int(state_dim),
                action_dim=int(action_dim), action_frame=frame, num_cameras=1)
    base.update(overrides)
    return ACTConfig(**base)


def train_preset(name: str, **overrides) -> TrainConfig:
    """The TrainConfig of preset ``name``; ``overrides``: any TrainConfig field (num_steps, batch_size, seed)."""
    _check_name(name)
    return TrainConfig(**{**_TRAIN[name], **overrides})
