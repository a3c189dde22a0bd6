"""Frozen experiment configuration: model, features, losses, optimiser, training.

Configs are code: `configs/<preset>.py` each define `get_config()` returning an
`ExperimentConfig`; `serialize` round-trips them through JSON and applies dotted
overrides, `presets.load_config` loads them by name.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Union

DPE_TARGETS = ("agents", "map", "both")
ROUTERS = ("scene_aware", "mlp")
HISTORY_ENCODERS = ("conv",)
DATA_SOURCES = ("synthetic", "shards", "womd")


@dataclasses.dataclass(frozen=True)
class FeatureConfig:
    """Static caps and geometry of the model inputs (all features are padded).

    Attributes:
      num_agents: neighbour agent slots N_a (the AV is not counted).
      num_history: history frames per agent, incl. the current one (WOMD: 11).
      num_future: future steps of targets and plans (WOMD: 80).
      num_polylines: map polyline slots M (the M nearest pieces are kept).
      points_per_polyline: points per map polyline piece P.
      max_map_pieces: host/once-per-scenario cap on polyline pieces before the
        nearest-M selection (`features.prepare_map_polylines`).
      num_ref_lines: reference-line slots R fed to the decoder.
      ref_points: points per reference line Q after resampling.
      ref_spacing: resampling step along a reference line [m].
      ref_max_offset: a reference line further than this from the AV is invalid.
      radius: agents and map pieces beyond this distance are dropped [m].
      stored_ref_lines: lines kept by `reference_lines.build_reference_lines`.
      stored_ref_points: points per stored line (1 m apart).
      ref_build_length: DFS path length target when building lines [m].
      ref_min_length: shortest accepted DFS path (unless none is longer) [m].
      ref_back_margin: stored lines start this far behind the AV [m].
      lane_connect_tol: successor if first/last points are this close [m].
      lane_connect_heading: max heading change at a lane connection [rad].
      lane_bridge_tol: a lane without successor connects to a lane starting
        ahead within this gap [m].
      lane_start_radius: the AV "is on" lanes within this distance [m].
      lane_start_heading: ... and heading difference [rad].
      include_bike_lanes: bike lanes (type 3) join the lane graph.
      num_edge_points: road-edge samples nearest the logged AV path kept in
        the targets for the drivable-area loss.
    """

    num_agents: int = 48
    num_history: int = 11
    num_future: int = 80
    num_polylines: int = 128
    points_per_polyline: int = 20
    max_map_pieces: int = 1536
    num_ref_lines: int = 4
    ref_points: int = 120
    ref_spacing: float = 1.0
    ref_max_offset: float = 15.0
    radius: float = 120.0
    stored_ref_lines: int = 8
    stored_ref_points: int = 400
    ref_build_length: float = 380.0
    ref_min_length: float = 120.0
    ref_back_margin: float = 10.0
    lane_connect_tol: float = 1.0
    lane_connect_heading: float = 1.0
    lane_bridge_tol: float = 5.0
    lane_start_radius: float = 3.0
    lane_start_heading: float = 1.0
    include_bike_lanes: bool = False
    num_edge_points: int = 512

    def __post_init__(self):
        for name in (
            "num_edge_points",
            "num_agents",
            "num_history",
            "num_future",
            "num_polylines",
            "points_per_polyline",
            "max_map_pieces",
            "num_ref_lines",
            "ref_points",
            "stored_ref_lines",
            "stored_ref_points",
        ):
            _check_positive_int(self, name)
        if self.points_per_polyline < 2:
            raise ValueError("FeatureConfig.points_per_polyline must be >= 2")
        if self.max_map_pieces < self.num_polylines:
            raise ValueError(
                f"FeatureConfig.max_map_pieces ({self.max_map_pieces}) must be >= "
                f"num_polylines ({self.num_polylines})"
            )
        if self.ref_spacing <= 0 or self.radius <= 0:
            raise ValueError("FeatureConfig.ref_spacing and radius must be > 0")


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Sizes and ablation switches of the CarPLAN model.

    Attributes:
      dim: model width D.
      num_heads: attention heads (encoder and decoder).
      encoder_layers: scene transformer depth.
      decoder_layers: decoder depth L_dec (layer 0 always has a dense FFN).
      num_modes: longitudinal modes K per reference line.
      num_future: future steps of every trajectory (WOMD: 80).
      ffn_ratio: hidden/D of the encoder MLPs and the ReLU FFNs.
      drop_path: max drop-path rate (encoder, linearly increasing per layer).
      dropout: decoder attention / residual / FFN dropout.
      state_dropout: probability to key-mask each of the AV's v, a, yaw-rate
        tokens in training (PLUTO's state dropout).
      fourier_bands: frequencies of the Fourier positional embedding.
      history_encoder: agent-history encoder ('conv': temporal conv net).
      use_dpe: train with the DispHead (displacement-aware predictive encoding).
      dpe_target: which elements the DispHead predicts: 'agents', 'map', 'both'.
      use_sse: scene-specific experts (MoE FFN) in decoder layers 1..L-1.
      router: 'scene_aware' (own SA + CA block, paper eq. 1) or 'mlp' (a linear
        gate on the layer's features, the "SSE without SAR" ablation).
      num_experts: routed experts N.
      top_k: routed experts per token (int, or 'all').
      num_shared_experts: shared experts N_s (0 switches them off).
      expert_hidden: hidden width of one SwiGLU expert.
      dense_swiglu_hidden: hidden width of layer 0's SwiGLU FFN (with SSE).
      norm_topk: renormalise the top-K router weights to sum to 1.
      use_aux_prediction: train PLUTO's auxiliary agent-prediction head.
      disp_scale: DispHead regresses displacement / disp_scale [m].
      route_embedding: add an on-route embedding to lane map tokens and to the
        reference lines (False only for checkpoints trained without it).
      router_norm: LayerNorm on the router features before the gate.
      traj_smoothing: sigma [steps] of the fixed Gaussian time filter on the
        trajectory head's outputs (0 = off, as trained before it existed).
      points_hidden: first hidden width h of the PointNets over map-piece and
        reference-line points (h -> 2h -> D per point); PLUTO's 128 is the
        default, which a saved config without the field selects.
      points_fill_padding: those PointNets give padded points the first valid
        point's input and max-pool plain (`layers.PointsEncoder.fill_padding`).
    """

    dim: int = 128
    num_heads: int = 4
    encoder_layers: int = 4
    decoder_layers: int = 4
    num_modes: int = 12
    num_future: int = 80
    ffn_ratio: int = 4
    drop_path: float = 0.2
    dropout: float = 0.1
    state_dropout: float = 0.75
    fourier_bands: int = 64
    history_encoder: str = "conv"
    use_dpe: bool = True
    dpe_target: str = "both"
    use_sse: bool = True
    router: str = "scene_aware"
    num_experts: int = 16
    top_k: Union[int, str] = 2  # noqa: UP007 (dataclass field type used by override)
    num_shared_experts: int = 2
    expert_hidden: int = 80
    dense_swiglu_hidden: int = 128
    norm_topk: bool = True
    use_aux_prediction: bool = False
    disp_scale: float = 1.0
    route_embedding: bool = False
    router_norm: bool = False
    traj_smoothing: float = 0.0
    points_hidden: int = 128
    points_fill_padding: bool = False

    def __post_init__(self):
        for name in (
            "dim",
            "num_heads",
            "encoder_layers",
            "decoder_layers",
            "num_modes",
            "num_future",
            "ffn_ratio",
            "num_experts",
            "expert_hidden",
            "dense_swiglu_hidden",
            "fourier_bands",
            "points_hidden",
        ):
            _check_positive_int(self, name)
        if self.dim % self.num_heads:
            raise ValueError(
                f"ModelConfig.dim ({self.dim}) must be divisible by num_heads "
                f"({self.num_heads})"
            )
        if self.dpe_target not in DPE_TARGETS:
            raise ValueError(
                f"ModelConfig.dpe_target={self.dpe_target!r} not in {DPE_TARGETS}"
            )
        if self.router not in ROUTERS:
            raise ValueError(f"ModelConfig.router={self.router!r} not in {ROUTERS}")
        if self.history_encoder not in HISTORY_ENCODERS:
            raise ValueError(
                f"ModelConfig.history_encoder={self.history_encoder!r} not in "
                f"{HISTORY_ENCODERS}"
            )
        if self.top_k != "all":
            if not isinstance(self.top_k, int) or isinstance(self.top_k, bool):
                raise ValueError(
                    f"ModelConfig.top_k must be an int or 'all', got {self.top_k!r}"
                )
            if not 1 <= self.top_k <= self.num_experts:
                raise ValueError(
                    f"ModelConfig.top_k={self.top_k} must be in [1, num_experts="
                    f"{self.num_experts}]"
                )
        if self.num_shared_experts < 0:
            raise ValueError("ModelConfig.num_shared_experts must be >= 0")
        for name in ("drop_path", "dropout", "state_dropout"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ValueError(f"ModelConfig.{name} must be in [0, 1)")

    @property
    def num_routed_active(self) -> int:
        """K as an int (`'all'` -> num_experts)."""
        return self.num_experts if self.top_k == "all" else int(self.top_k)

    @property
    def num_moe_layers(self) -> int:
        """Decoder layers with an MoE FFN (0 without SSE)."""
        return self.decoder_layers - 1 if self.use_sse else 0


@dataclasses.dataclass(frozen=True)
class LossConfig:
    """Loss weights. L_total = reg + cls + disp + bal (+ ref_free, pred).

    Attributes:
      w_reg: smooth-L1 regression of the target mode.
      w_cls: cross-entropy over the mode scores.
      w_ref_free: smooth-L1 of the fallback (reference-free) trajectory.
      w_disp: DispHead displacement loss (used when model.use_dpe).
      bal_alpha: coefficient of the DeepSeekMoE balance loss (per MoE layer,
        summed; CarPLAN's code: 0.001 x 2).
      w_pred: auxiliary agent prediction (used when model.use_aux_prediction).
      smooth_l1_beta: transition point of every smooth-L1.
      z_alpha: coefficient of the ST-MoE router z-loss (per MoE layer, summed).
      w_drivable: PLUTO's drivable-area cost on the target mode (0 = off).
      drivable_all_modes: apply the drivable-area cost to every valid mode.
    """

    w_reg: float = 1.0
    w_cls: float = 1.0
    w_ref_free: float = 1.0
    w_disp: float = 1.0
    bal_alpha: float = 0.002
    w_pred: float = 1.0
    smooth_l1_beta: float = 1.0
    z_alpha: float = 0.001
    w_drivable: float = 1.0
    drivable_all_modes: bool = False


@dataclasses.dataclass(frozen=True)
class AugmentConfig:
    """State-perturbation augmentation (PLUTO / PlanTF; `carplan_jax.training.augment`).

    Attributes:
      perturb_prob: probability to perturb a training sample's AV state.
      max_x, max_y: position bounds along / across the AV heading [m].
      max_yaw: heading bound [rad].
      max_speed, max_accel, max_yaw_rate: bounds of the v [m/s], a [m/s^2]
        and yaw-rate [rad/s] offsets of the AV state input.
      min_speed: samples slower than this are never perturbed [m/s].
      blend_horizon: the re-fitted target rejoins the log after this [s].
    """

    perturb_prob: float = 0.0
    max_x: float = 1.0
    max_y: float = 0.75
    max_yaw: float = 0.35
    max_speed: float = 1.0
    max_accel: float = 0.5
    max_yaw_rate: float = 0.1
    min_speed: float = 1.0
    blend_horizon: float = 3.0

    def __post_init__(self):
        if not 0.0 <= self.perturb_prob <= 1.0:
            raise ValueError("AugmentConfig.perturb_prob must be in [0, 1]")
        if self.blend_horizon <= 0:
            raise ValueError("AugmentConfig.blend_horizon must be > 0")


@dataclasses.dataclass(frozen=True)
class OptimConfig:
    """Optimizer settings (PLUTO's, with the schedule expressed per step).

    Attributes:
      learning_rate: peak learning rate reached at the end of warmup.
      end_learning_rate: learning rate at the end of the cosine decay.
      warmup_fraction: share of the total steps spent in linear warmup from 0.
      warmup_steps: explicit warmup length; overrides `warmup_fraction` when >= 0.
      weight_decay: decoupled AdamW weight decay applied to masked-in kernels.
      b1: Adam first-moment decay.
      b2: Adam second-moment decay.
      eps: Adam epsilon.
      grad_clip: clip gradients to this global norm (0 disables clipping).
      decay_param_names: parameter leaf names that receive weight decay (the
        kernels of Dense/Conv/attention projections and stacked expert kernels).
        Biases, LayerNorm scales, embeddings and raw learned tensors are excluded.
      flat: run the clip and AdamW on all parameters raveled into one vector
        (`optim.make_optimizer`): the same update up to float rounding (the
        global norm's summation order), a train step that compiles much faster
        (XLA sees a few vector ops instead of ~20 per leaf, over hundreds of
        leaves), and an optimizer state of one vector per moment.
    """

    learning_rate: float = 1e-3
    end_learning_rate: float = 1e-6
    warmup_fraction: float = 0.12
    warmup_steps: int = -1
    weight_decay: float = 1e-4
    b1: float = 0.9
    b2: float = 0.999
    eps: float = 1e-8
    grad_clip: float = 5.0
    decay_param_names: tuple[str, ...] = ("kernel",)
    flat: bool = False

    def __post_init__(self):
        if not self.learning_rate > 0:
            raise ValueError(
                f"OptimConfig.learning_rate must be > 0, got {self.learning_rate!r}"
            )
        if self.end_learning_rate < 0:
            raise ValueError(
                "OptimConfig.end_learning_rate must be >= 0, got "
                f"{self.end_learning_rate!r}"
            )
        if not 0.0 <= self.warmup_fraction < 1.0:
            raise ValueError(
                "OptimConfig.warmup_fraction must be in [0, 1), got "
                f"{self.warmup_fraction!r}"
            )
        if self.weight_decay < 0:
            raise ValueError(
                f"OptimConfig.weight_decay must be >= 0, got {self.weight_decay!r}"
            )
        if self.grad_clip < 0:
            raise ValueError(
                f"OptimConfig.grad_clip must be >= 0, got {self.grad_clip!r}"
            )
        # JSON round trips turn tuples into lists; keep the field hashable.
        object.__setattr__(self, "decay_param_names", tuple(self.decay_param_names))


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """The training loop and its data.

    Attributes:
      batch_size: global batch size (all devices and hosts together).
      num_steps: total optimizer steps of the run (the schedule's length).
      seed: run seed (params init, per-step RNG, data order).
      log_every: steps between progress-bar/log updates of averaged metrics.
      eval_every: steps between validations (0: only at the end).
      ckpt_every: steps between periodic checkpoints (a final one is always saved).
      keep_last: most recent checkpoints kept.
      keep_best: best-by-validation checkpoints kept.
      best_metric: validation metric ranking checkpoints (lower is better).
      eval_size: scenes in the fixed held-out validation set.
      eval_batch_size: batch size of validation.
      data_source: 'synthetic' (fresh generated scenes), 'shards' (saved
        `waymax_lite.io` shards) or 'womd' (WOMD TFRecords).
      data_path: glob(s), comma-separated, of shard/WOMD files (train).
      eval_data_path: glob of validation files for 'shards'/'womd' (default:
        the first `eval_size` scenes of `data_path`, which training then skips).
      synthetic_pool: 'synthetic' source: size of the fixed pool of generated
        train-split scenes trained on for many epochs (generated once and
        cached as ready samples); 0 generates fresh scenes every step (exact
        but generation-bound: ~0.3 s per scene on one core).
      cache_dir: where ready sample tables are cached ('' = ~/.cache/carplan_jax).
      shuffle: shuffle finite sources every epoch.
      prefetch: batches prepared ahead on the background thread.
      num_workers: processes generating synthetic scenes, or decoding and
        building samples of a stream (1 = in-process).
      stream: 'shards' / 'womd': stream `data_path` (file-sharded, shuffled,
        bounded memory, exact resume; `carplan_jax.data.stream`) instead of loading
        it whole into memory and caching it as one sample table. Use it for
        anything larger than a few thousand scenarios.
      shuffle_buffer: records in the stream's shuffle buffer.
      feature_cache: with `stream`: build every file's samples once into an
        on-disk store under `cache_dir` (keyed by the files, the feature and
        dataset configs and the decoder / feature code) and stream ready
        samples from it; later runs and epochs skip decoding. Several
        processes on a shared filesystem build the missing shards each
        (atomic writes: correct, but duplicated work; build it once first).
      export_policy: write the policy-only params to `workdir/policy` at the end.
      train_samples: 'synthetic' source: distinct training samples written once
        to an on-disk sample store (`data.write_sample_store`) and reused by
        later runs; 0 uses `synthetic_pool` instead.
      windows_per_scene: samples per generated episode (91-step windows).
      window_stride: steps between the windows of one episode.
      scenes_per_shard: generated episodes per store shard.
      closed_loop_every: steps between closed-loop validations on
        `synthetic-dev` (0: none); with it the best checkpoint is the one with
        the highest closed-loop AR[95:75] (ties: lower OR).
      closed_loop_scenes: `synthetic-dev` scenes of each closed-loop validation.
      closed_loop_batch_size: scenes per jitted rollout call.
      closed_loop_agents: 'idm' (reactive) or 'log' (non-reactive) others.
      fast_compile: compile the run's programs (train step, init, validation,
        closed-loop rollout) for compile speed, not run speed
        (`carplan_jax.training.xla_options`): for short runs such as `tiny`'s.
    """

    batch_size: int = 32
    num_steps: int = 5000
    seed: int = 0
    log_every: int = 50
    eval_every: int = 500
    ckpt_every: int = 500
    keep_last: int = 3
    keep_best: int = 1
    best_metric: str = "val/ade"
    eval_size: int = 128
    eval_batch_size: int = 32
    data_source: str = "synthetic"
    data_path: str = ""
    eval_data_path: str = ""
    synthetic_pool: int = 2048
    cache_dir: str = ""
    shuffle: bool = True
    prefetch: int = 4
    num_workers: int = 1
    stream: bool = False
    shuffle_buffer: int = 1024
    feature_cache: bool = False
    export_policy: bool = True
    train_samples: int = 0
    windows_per_scene: int = 8
    window_stride: int = 10
    scenes_per_shard: int = 64
    closed_loop_every: int = 0
    closed_loop_scenes: int = 0
    closed_loop_batch_size: int = 16
    closed_loop_agents: str = "idm"
    fast_compile: bool = False

    def __post_init__(self):
        for name in ("batch_size", "num_steps", "log_every", "keep_last"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(
                    f"TrainConfig.{name} must be a positive int, got {value!r}"
                )
        for name in (
            "eval_every",
            "ckpt_every",
            "keep_best",
            "eval_size",
            "synthetic_pool",
            "train_samples",
            "closed_loop_every",
            "closed_loop_scenes",
            "shuffle_buffer",
        ):
            if getattr(self, name) < 0:
                raise ValueError(f"TrainConfig.{name} must be >= 0")
        for name in (
            "windows_per_scene",
            "window_stride",
            "scenes_per_shard",
            "closed_loop_batch_size",
        ):
            if getattr(self, name) < 1:
                raise ValueError(f"TrainConfig.{name} must be >= 1")
        if self.closed_loop_agents not in ("idm", "log"):
            raise ValueError("TrainConfig.closed_loop_agents must be 'idm' or 'log'")
        if self.eval_batch_size < 1 or self.prefetch < 1 or self.num_workers < 1:
            raise ValueError(
                "TrainConfig.eval_batch_size, prefetch and num_workers must be >= 1"
            )
        if self.data_source not in DATA_SOURCES:
            raise ValueError(
                f"TrainConfig.data_source={self.data_source!r} not in {DATA_SOURCES}"
            )
        if self.feature_cache and not self.stream:
            raise ValueError("TrainConfig.feature_cache needs stream=true")
        if self.stream and self.data_source == "synthetic":
            raise ValueError(
                "TrainConfig.stream needs data_source 'shards' or 'womd' (synthetic "
                "scenes are generated or read from the sample store)"
            )


@dataclasses.dataclass(frozen=True)
class ExperimentConfig:
    """Everything one run needs; saved as JSON beside each checkpoint."""

    name: str = "paper"
    model: ModelConfig = dataclasses.field(default_factory=ModelConfig)
    features: FeatureConfig = dataclasses.field(default_factory=FeatureConfig)
    loss: LossConfig = dataclasses.field(default_factory=LossConfig)
    augment: AugmentConfig = dataclasses.field(default_factory=AugmentConfig)
    optim: OptimConfig = dataclasses.field(default_factory=OptimConfig)
    train: TrainConfig = dataclasses.field(default_factory=TrainConfig)

    def __post_init__(self):
        if self.model.num_future != self.features.num_future:
            raise ValueError(
                f"model.num_future ({self.model.num_future}) != features.num_future "
                f"({self.features.num_future})"
            )


def _check_positive_int(cfg: Any, name: str) -> None:
    value = getattr(cfg, name)
    if not isinstance(value, int) or isinstance(value, bool) or value < 1:
        raise ValueError(
            f"{type(cfg).__name__}.{name} must be a positive int, got {value!r}"
        )
