"""obact_jax: Observer-Actor active-vision imitation learning with sparse-view Gaussian Splatting, in JAX.

Subpackages (import what you need; heavy ones such as ``sim`` load MuJoCo):
    geometry  SO3/SE3/Sim3, pinhole cameras, Umeyama/Kabsch/RANSAC
    optim     pure-JAX optimisers (init/update pairs) and an SE(3) manifold step
"""

__version__ = "0.1.0"

from obact_jax import geometry, optim  # noqa: E402,F401
