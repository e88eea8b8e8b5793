# sdmb-bench: the one source of configuration.
# Snakemake reads this file as its configfile, DVC as its params, the `sdmb` CLI directly.
# Reference hyperparameters live under `methods`; a profile picks tasks, seeds and methods and
# overrides what a CPU cannot afford. Every table states the profile that produced it.

profile: quick          # the default; `snakemake --config profile=smoke ...` or `sdmb --profile smoke ...`
device: auto            # cuda when present, else cpu

paths:
  data: data                  # data/<task>/: Minari datasets + dataset.json (DVC-tracked)
  behaviour: data/behaviour   # behaviour policies of locally generated datasets
  checkpoints: checkpoints    # checkpoints/<task>/<method>/seed<k>/model.pt
  results: results            # results/runs/<task>/<method>/seed<k>/metrics.json, tables

energy:
  e_mac_pj: 4.6   # 45 nm, 32-bit float multiply-accumulate (Horowitz 2014)
  e_ac_pj: 0.9    # 45 nm, 32-bit float accumulate

# Behaviour policies for locally generated datasets (D4RL protocol; sdmb/behaviour.py).
# The defaults follow D4RL (SAC, 1M steps, 1M-step datasets); GenerationConfig documents each knob.
# CPU profiles use PPO instead: ~1.3k Hopper steps/s against SAC's ~75 here (measured), and
# PPO reaches Hopper's medium return (1/3 of D4RL's expert, 1078) in ~140k steps (~2 min).
generation:
  defaults: {algorithm: sac, total_timesteps: 1000000, dataset_steps: 1000000, eval_every: 10000, eval_episodes: 10}
  domains:
    pendulum:   # the smoke domain: no D4RL reference, so its expert return is the maximum, 200
      {algorithm: ppo, total_timesteps: 30000, eval_every: 2000, eval_episodes: 5, expert_return: 200.0,
       dataset_steps: 10000, random_episodes: 20}

# Reference hyperparameters (DESIGN.md "Methods"): what the `paper` profile runs.
methods:
  bc:
    model: {hidden_dim: 256, n_hidden: 2}
    train: {batch_size: 256, lr: 1.0e-3, weight_decay: 0.0, schedule: constant, grad_clip: 0.0}
  dt:
    model: {}   # DTConfig defaults: K 20, embed 128, 3 layers, 1 head, dropout 0.1
    train: {batch_size: 64, lr: 1.0e-4, weight_decay: 1.0e-4, schedule: linear-warmup, warmup_fraction: 0.1, grad_clip: 0.25}

profiles:
  smoke:        # CI: one tiny task made locally in seconds, one seed, every method, minutes on 2 cores
    tasks: [pendulum-medium]
    seeds: [0]
    methods: [bc, dt]
    dataset_sources: [local, generate]
    train: {steps: 300, eval_every: 150, eval_episodes: 3, log_every: 50}
    evaluation: {episodes: 5}
    overrides:
      dt: {model: {embed_dim: 32, n_layers: 1, context_length: 10}}
    bootstrap_reps: 200

  quick:        # default: a real but CPU-sized run, locally generated data, ~1-2 h on 2 cores
    tasks: [hopper-medium, hopper-medium-replay]
    seeds: [0, 1, 2]
    methods: [bc, dt]
    dataset_sources: [local, generate]
    generation:
      domains:
        hopper: {algorithm: ppo, total_timesteps: 300000, eval_every: 20000, eval_episodes: 5, dataset_steps: 100000,
                 random_episodes: 20}
    train: {steps: 2000, eval_every: 1000, eval_episodes: 5}
    evaluation: {episodes: 10}
    bootstrap_reps: 2000

  paper:        # the paper's protocol: all 21 tasks, reference sizes and steps; for a GPU or a cluster
    tasks: [halfcheetah-medium, halfcheetah-medium-replay, halfcheetah-medium-expert,
            hopper-medium, hopper-medium-replay, hopper-medium-expert,
            walker2d-medium, walker2d-medium-replay, walker2d-medium-expert,
            pen-expert, pen-human, pen-cloned, door-expert, door-human, door-cloned,
            hammer-expert, hammer-human, hammer-cloned, relocate-expert, relocate-human, relocate-cloned]
    seeds: [0, 1, 2, 3, 4]
    methods: [bc, dt]
    dataset_sources: [local, minari, generate]
    train: {steps: 100000, eval_every: 10000, eval_episodes: 10}
    evaluation: {episodes: 10}
    bootstrap_reps: 50000
