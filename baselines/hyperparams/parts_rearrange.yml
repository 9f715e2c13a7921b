# Hyperparameters for PartsRearrange-v2 in rl-zoo3 format.
#
# rl-zoo3 reads one file per algorithm, keyed by env id (hyperparams/ppo.yml ->
# PartsRearrange-v2: {...}). This file holds the entries of several algorithms, one top-level
# section each; every section is exactly such a per-algorithm file. `parts-bench train`
# reads its defaults from here (baselines.rl.train.hyperparameters; HYPERPARAMS in train.py
# holds the same values, checked by tests/test_rl.py). For rl-zoo3, extract a section:
#
#   python -c "import yaml,sys; d=yaml.safe_load(open('baselines/hyperparams/parts_rearrange.yml')); yaml.safe_dump(d['sac_her'], sys.stdout)" > sac.yml
#   python -m rl_zoo3.train --algo sac --env PartsRearrange-v2 --gym-packages parts_env \
#       --conf-file sac.yml --env-kwargs n_parts:1 noise:"'medium'" max_episode_steps:400
#
# env_wrapper is the stack `parts-bench train` builds (rl-zoo3 applies it in list order):
# the estimator's belief (EstimatorWrapper), for PPO the potential-based shaping
# (ShapingWrapper, = --shaping potential; not for HER: it is not a function of the goals)
# and the normalised features (FeatureWrapper). `parts-bench train` adds the TimeLimit
# itself (--max-episode-steps, default 200 + 200 p); with rl-zoo3 pass it in --env-kwargs.

ppo:
  PartsRearrange-v2:
    n_timesteps: !!float 2e6
    policy: MultiInputPolicy
    n_envs: 2
    n_steps: 1024
    batch_size: 256
    n_epochs: 10
    learning_rate: !!float 3e-4
    gamma: 0.99
    gae_lambda: 0.95
    clip_range: 0.2
    ent_coef: 0.0
    max_grad_norm: 0.5
    policy_kwargs: "dict(net_arch=[128, 128], log_std_init=-0.5)"
    env_wrapper:   # = parts-bench train --estimator opt-pf --shaping potential
      - estimators.wrapper.EstimatorWrapper:
          estimator: opt-pf
          estimator_kwargs: {n_particles: 100, motion: control-input}
      - baselines.rl.features.ShapingWrapper:
          gamma: 0.99
          scale: 1.0
          env_weight: 0.01
          success_bonus: 10.0
      - baselines.rl.features.FeatureWrapper:
          reward_scale: 1.0

recurrentppo:
  PartsRearrange-v2:
    n_timesteps: !!float 2e6
    policy: MultiInputLstmPolicy
    n_envs: 2
    n_steps: 1024
    batch_size: 512       # RecurrentPPO costs ~5x PPO per step on CPU: fewer, larger
    n_epochs: 5           # minibatches and a 64-unit LSTM (380 vs 180 steps/s measured)
    learning_rate: !!float 3e-4
    gamma: 0.99
    gae_lambda: 0.95
    clip_range: 0.2
    ent_coef: 0.0
    max_grad_norm: 0.5
    policy_kwargs: "dict(net_arch=[128], lstm_hidden_size=64, log_std_init=-0.5)"
    env_wrapper:   # = parts-bench train --recurrent --estimator raw --shaping potential
      - estimators.wrapper.EstimatorWrapper:
          estimator: raw
      - baselines.rl.features.ShapingWrapper:
          gamma: 0.99
          scale: 1.0
          env_weight: 0.01
          success_bonus: 10.0
      - baselines.rl.features.FeatureWrapper:
          reward_scale: 1.0

sac:
  PartsRearrange-v2:
    n_timesteps: !!float 3e5
    policy: MultiInputPolicy
    n_envs: 1
    buffer_size: 300000
    batch_size: 256
    learning_rate: !!float 1e-3
    gamma: 0.98
    tau: 0.05
    learning_starts: 1000
    train_freq: 1
    gradient_steps: 1
    policy_kwargs: "dict(net_arch=[256, 256])"
    env_wrapper:
      - estimators.wrapper.EstimatorWrapper:
          estimator: opt-pf
          estimator_kwargs: {n_particles: 100, motion: control-input}
      - baselines.rl.features.FeatureWrapper:
          reward_scale: 0.1

sac_her:
  PartsRearrange-v2:
    n_timesteps: !!float 3e5
    policy: MultiInputPolicy
    n_envs: 1
    buffer_size: 300000
    batch_size: 256
    learning_rate: !!float 1e-3
    gamma: 0.98
    tau: 0.05
    learning_starts: 1000
    train_freq: 1
    gradient_steps: 1
    replay_buffer_class: HerReplayBuffer
    replay_buffer_kwargs: "dict(goal_selection_strategy='future', n_sampled_goal=4)"
    policy_kwargs: "dict(net_arch=[256, 256])"
    env_wrapper:
      - estimators.wrapper.EstimatorWrapper:
          estimator: opt-pf
          estimator_kwargs: {n_particles: 100, motion: control-input}
      - baselines.rl.features.FeatureWrapper:
          reward_scale: 0.1
