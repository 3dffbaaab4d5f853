"""Gymnasium environments of the toolkit (registered on `import dissect_env`).

    import gymnasium as gym, dissect_env
    env = gym.make("TissueRetraction-v0")                       # one tissue, CPU
    envs = gym.make_vec("TissueRetraction-v0", num_envs=64, device="cuda")  # batched FEM
    envs = gym.make_vec("TissueRetraction-v0", num_envs=1024, shards=8, device="cuda")  # 8 procs

`base` holds the simulator (FEM tissue + PSM + camera), `retraction` the task, `rewards` its
terms, `layout` how a tissue is placed and attached, `vector` the batched env and the SB3
adapter, `sharded` batched envs in worker processes, `render` the rgb_array frame.
"""

from dissect_env.envs.base import SceneConfig, TissueSceneEnv, make_camera
from dissect_env.envs.retraction import (
    TissueRetractionConfig,
    TissueRetractionEnv,
    default_config,
)
from dissect_env.envs.rewards import RewardWeights

__all__ = [
    "RewardWeights",
    "SceneConfig",
    "TissueRetractionConfig",
    "TissueRetractionEnv",
    "TissueSceneEnv",
    "default_config",
    "make_camera",
]
