"""The first version of the `cpu` preset (the shipped `checkpoints/carplan_cpu`
and `checkpoints/baseline_cpu` were trained with it).

Same architecture as `paper` (DPE + CMD with a scene-aware router), narrower and
shallower, with fewer tokens: D = 64, 2 encoder + 3 decoder layers, 8 routed
experts top-2 plus 1 shared, 16 agents, 64 map pieces of 20 points (they reach
about 80 m along the route, the length of an 8 s plan), 3 reference lines.
"""

from carplan_jax.config import schema as _config


def get_config() -> _config.ExperimentConfig:
    return _config.ExperimentConfig(
        name="cpu_v1",
        model=_config.ModelConfig(
            dim=64,
            num_heads=4,
            encoder_layers=2,
            decoder_layers=3,
            num_modes=6,
            fourier_bands=16,
            num_experts=8,
            top_k=2,
            num_shared_experts=1,
            expert_hidden=64,
            use_aux_prediction=True,
            route_embedding=True,
            router_norm=True,
            traj_smoothing=2.0,
            dense_swiglu_hidden=128,
            drop_path=0.1,
        ),
        features=_config.FeatureConfig(
            num_agents=16,
            num_polylines=64,
            points_per_polyline=20,
            max_map_pieces=1024,
            num_edge_points=256,
            num_ref_lines=3,
            ref_points=40,
            ref_spacing=3.0,
        ),
        augment=_config.AugmentConfig(perturb_prob=0.5),
        optim=_config.OptimConfig(learning_rate=1e-3, warmup_steps=200),
        # 200,000 distinct samples (8 windows per episode), written once by 2
        # processes; checkpoints chosen by closed-loop AR on 256 dev scenes.
        train=_config.TrainConfig(
            batch_size=32,
            num_steps=5000,
            log_every=50,
            train_samples=200_000,
            num_workers=2,
            closed_loop_every=500,
            closed_loop_scenes=256,
        ),
    )
