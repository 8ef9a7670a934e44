"""World model on the (masked) latent: the model, its likelihood and its file (``model``), its
NLL training and the tuples it learns from (``training``), the rollouts the planner scores
candidates with (``rollout``), their shared primitives (``layers``), the Pallas kernel
(``pallas_rollout``) and bootstrapped ensembles with their propagation (``ensemble``). The
public names of ``model``, ``training``, ``rollout`` and ``ensemble`` are re-exported here, so
``from mqvae_jax import world as W`` gives the whole world-model API."""

from mqvae_jax.world.layers import check_pallas_options, mlp_layers, rational_tanh  # noqa: F401
from mqvae_jax.world.model import (  # noqa: F401
    ENSEMBLE_FORMAT_VERSION, FORMAT_VERSION, WorldModel, WorldModelConfig, WorldModelError, beta_nll, beta_nll_terms,
    decode_states, divergence_bound, fold_input_standardization, init_world_model, input_standardization, layer_sizes,
    load_world_model, nll, nll_terms, param_count, save_world_model, unmask_latent,
)
from mqvae_jax.world.training import (  # noqa: F401
    bootstrap_rows, latent_transitions, train_world_model, train_world_models,
)
from mqvae_jax.world.rollout import (  # noqa: F401
    WorldModelFn, default_rollout_layout, generic_scores_hak, model_fn, open_loop, rollout_scores, scores_hak,
)
from mqvae_jax.world.ensemble import (  # noqa: F401
    PROPAGATIONS, EnsembleModelFn, WorldEnsemble, member_keys, stack_world_models, train_world_ensembles,
)
