"""The paper's sizes: D = 128, 4 + 4 layers, 16 routed experts top-2, 2 shared."""

from carplan_jax.config import schema as _config


def get_config() -> _config.ExperimentConfig:
    return _config.ExperimentConfig(
        name="paper",
        model=_config.ModelConfig(
            use_aux_prediction=True,
            route_embedding=True,
            router_norm=True,
            traj_smoothing=2.0,
        ),
        features=_config.FeatureConfig(),
        loss=_config.LossConfig(),
        optim=_config.OptimConfig(learning_rate=1e-3, warmup_steps=3000),
        augment=_config.AugmentConfig(perturb_prob=0.5),
        train=_config.TrainConfig(batch_size=128, num_steps=200_000, log_every=100),
    )
