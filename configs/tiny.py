"""Tiny sizes for tests and CI smoke runs (compiles and runs in seconds)."""

from carplan_jax.config import schema as _config


def get_config() -> _config.ExperimentConfig:
    return _config.ExperimentConfig(
        name="tiny",
        model=_config.ModelConfig(
            dim=16,
            num_heads=2,
            encoder_layers=1,
            decoder_layers=2,
            num_modes=3,
            ffn_ratio=2,
            fourier_bands=4,
            num_experts=4,
            top_k=2,
            num_shared_experts=1,
            expert_hidden=8,
            use_aux_prediction=True,
            route_embedding=True,
            router_norm=True,
            traj_smoothing=2.0,
            dense_swiglu_hidden=16,
        ),
        features=_config.FeatureConfig(
            num_agents=4,
            num_polylines=8,
            points_per_polyline=5,
            max_map_pieces=256,
            num_ref_lines=2,
            ref_points=12,
            ref_spacing=4.0,
            stored_ref_lines=4,
            stored_ref_points=200,
            ref_build_length=160.0,
            num_edge_points=32,
        ),
        augment=_config.AugmentConfig(perturb_prob=0.5),
        # The optimizer on one raveled vector: the train step compiles ~30 %
        # faster (`OptimConfig.flat`).
        optim=_config.OptimConfig(learning_rate=3e-3, warmup_steps=0, flat=True),
        # A small sample store (~10 generated episodes), 4 closed-loop dev
        # scenes, and programs compiled for compile speed (the run is mostly
        # compilation): a fresh clone's first step after ~55 s on 2 CPU cores.
        train=_config.TrainConfig(
            batch_size=4,
            num_steps=10,
            log_every=1,
            eval_size=8,
            train_samples=64,
            closed_loop_every=10,
            closed_loop_scenes=4,
            fast_compile=True,
        ),
    )
