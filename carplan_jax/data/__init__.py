"""Host-side input pipeline: (features, targets) batches for training and validation.

Sources (`TrainConfig.data_source`):
  * `synthetic`: scenes of the `synthetic-train` split (the benchmark splits are
    never read). With `train.train_samples > 0` they are written once to the
    on-disk sample store (`store`); otherwise generated on the fly. A fixed range
    of train-split indices (`HOLDOUT_SIZE`) is the held-out validation set.
  * `shards`: scenarios saved with `waymax_lite.io.write_shard` (any split).
  * `womd`: WOMD TFRecord files read with `waymax_lite.io.load_womd`.
  * a glob of any size, streamed (`stream`), optionally through a feature cache.

Modules: `schedule` (index order: pure functions of `(seed, step)`), `prefetch`
(the background thread), `sources` (scenes and the scenario -> sample builder),
`store` (sample tables and the on-disk store), `stream` (streaming over a glob),
`pipeline` (`make_run_data`: the input of one run), `errors` (`DataError`).
"""

from carplan_jax.data import stream
from carplan_jax.data.errors import DataError
from carplan_jax.data.pipeline import RunData, make_run_data
from carplan_jax.data.prefetch import InputStats, Prefetcher
from carplan_jax.data.schedule import (
    BENCHMARK_SPLIT,
    HOLDOUT_SIZE,
    TRAIN_SPLIT,
    epoch_permutation,
    global_indices,
    host_slice,
    pad_batch,
    stack,
)
from carplan_jax.data.sources import (
    NEVER_TRAIN_SPLITS,
    SampleBuilder,
    expand_paths,
    generate_states,
    leading_states,
    load_shard_states,
    load_womd_states,
    worker_builder,
)
from carplan_jax.data.store import (
    STORE_VERSION,
    SampleStore,
    SampleTable,
    cache_path,
    code_fingerprint,
    load_table,
    save_shard,
    save_table,
    store_key,
    write_sample_store,
)

__all__ = [
    "BENCHMARK_SPLIT",
    "HOLDOUT_SIZE",
    "NEVER_TRAIN_SPLITS",
    "STORE_VERSION",
    "TRAIN_SPLIT",
    "DataError",
    "InputStats",
    "Prefetcher",
    "RunData",
    "SampleBuilder",
    "SampleStore",
    "SampleTable",
    "cache_path",
    "code_fingerprint",
    "epoch_permutation",
    "expand_paths",
    "generate_states",
    "global_indices",
    "host_slice",
    "leading_states",
    "load_shard_states",
    "load_table",
    "load_womd_states",
    "make_run_data",
    "pad_batch",
    "save_shard",
    "save_table",
    "stack",
    "store_key",
    "stream",
    "worker_builder",
    "write_sample_store",
]
