"""Probe: `obact eval` with D405-like sensor noise patched into every wrist capture (scratch, not the library).
depth: + N(0, s0 (z/0.4 m)^2), half the depth-edge pixels (a 4-neighbour jump > 1 cm) and 2 % at random
dropped to 0 (no depth); rgb: + N(0, 3) levels.  Seeded per capture from the arm and its joints."""
import os, sys, zlib
os.environ.setdefault("MUJOCO_GL", "egl")
import dataclasses, numpy as np
from obact_jax.active import robot
S0 = float(os.environ.get("DEPTH_SIGMA_MM", "1.5")) * 1e-3
_capture = robot.capture
def noisy(renderer, task, ts, data, calib, arm, camera):
    obs = _capture(renderer, task, ts, data, calib, arm, camera)
    rng = np.random.default_rng(zlib.crc32(arm.encode() + np.round(obs.q_true, 6).tobytes()))
    d = obs.depth.astype(np.float64)
    valid = d > 0
    jump = np.zeros_like(d, bool)
    for ax in (0, 1):
        g = np.abs(np.diff(d, axis=ax)) > 0.01
        if ax == 0: jump[1:] |= g; jump[:-1] |= g
        else: jump[:, 1:] |= g; jump[:, :-1] |= g
    drop = (jump & (rng.random(d.shape) < 0.5)) | (rng.random(d.shape) < 0.02)
    dn = d + rng.normal(size=d.shape) * S0 * (d / 0.4) ** 2
    dn = np.where(valid & ~drop, dn, 0.0).astype(np.float32)
    rgb = np.clip(obs.rgb.astype(np.float64) + rng.normal(0, 3.0, obs.rgb.shape), 0, 255).astype(np.uint8)
    return dataclasses.replace(obs, depth=dn, rgb=rgb)
robot.capture = noisy
from obact_jax.cli import main
sys.exit(main(sys.argv[1:]))
