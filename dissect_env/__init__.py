"""Simulation side of the dissection toolkit: tissue geometry, FEM, sensing and environments."""

__version__ = "0.1.0"


def _register_envs() -> None:
    """Register the Gymnasium environments by import path (nothing heavy is imported here)."""
    try:
        from gymnasium.envs.registration import register, registry
    except ImportError:  # gymnasium is a dependency; keep `import dissect_env` working anyway
        return
    retraction = {
        "entry_point": "dissect_env.envs.retraction:TissueRetractionEnv",
        "vector_entry_point": "dissect_env.envs.sharded:make_vector_env",
    }
    envs = {
        "TissueRetraction-v0": {**retraction, "kwargs": {}},
        "TissueRetractionPhantom-v0": {**retraction, "kwargs": {"tissue": "phantom"}},
        "GraspPointSelection-v0": {
            "entry_point": "agents.grasp_selection:GraspPointSelectionEnv",
            "kwargs": {},
        },
    }
    for env_id, spec in envs.items():
        if env_id not in registry:
            register(id=env_id, **spec)


_register_envs()
