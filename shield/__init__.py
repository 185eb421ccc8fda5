"""The safety layer shared by every script: Table 1 constraints and env factory (`envs`), the
learned random-forest shield (`adaptive`) with its compiled JAX predictor (`forest`), and run
bookkeeping (`runs`). It knows nothing of PPO; the scripts own the algorithms."""

from shield.adaptive import (AdaptiveShield, all_action_rows, failures_after, load_initial_shield, multi_step_labels,
                             one_hot_features)
from shield.envs import (ENV_SPECS, EnvSpec, EnvSpecError, SafetyWrapper, UnknownEnvError, check_env, evaluate_episodes,
                         make_env, make_vector_env, register_env, resolve_env, step_outcome, supported_ids)
from shield.forest import ForestArrays, export_forest, forest_predict, on_rows

__all__ = ["AdaptiveShield", "ENV_SPECS", "EnvSpec", "EnvSpecError", "ForestArrays", "SafetyWrapper", "UnknownEnvError",
           "all_action_rows", "check_env", "evaluate_episodes", "export_forest", "failures_after", "forest_predict",
           "load_initial_shield", "make_env", "make_vector_env", "multi_step_labels", "on_rows", "one_hot_features",
           "register_env", "resolve_env", "step_outcome", "supported_ids"]
