# sdmb-bench: the one source of configuration.
# Snakemake reads this file as its configfile, DVC as its params, the `sdmb` CLI directly.
# Reference hyperparameters live under `methods`; a profile picks tasks, seeds and methods and
# overrides what a CPU cannot afford. Every table states the profile that produced it.

profile: mujoco         # the default; `snakemake --config profile=smoke ...` or `sdmb --profile smoke ...`
device: auto            # cuda when present, else cpu

paths:            # sdmb/core/layout.py decides the tree; profiles never share one
  frozen_profile: mujoco  # its committed outputs live at the repository root: data/, checkpoints/, results/, paper/
  profiles_root: out      # every other profile writes the same tree under out/<profile>/

energy:           # paper eq. 14; docs/ENERGY.md
  e_mac_pj: 4.6   # 45 nm, 32-bit float multiply-accumulate (Horowitz 2014)
  e_ac_pj: 0.9    # 45 nm, 32-bit float accumulate
  episodes: 2     # evaluation rollouts whose context windows (and firing rates) the counts are measured on
  max_steps: 200  # policy calls sampled from those rollouts

# Behaviour policies for locally generated datasets (D4RL protocol; sdmb/data/behaviour.py).
# The defaults follow D4RL (SAC, 1M steps, 1M-step datasets); GenerationConfig documents each knob.
# Medium is calibrated to D4RL's medium dataset (its mean return, sdmb/data/tasks.py D4RL_DATASETS): the first
# checkpoint whose stochastic return, measured on calibration_episodes fresh episodes, reaches it (or the best
# measured one below, if closer). CPU profiles use PPO instead: ~1.3k Hopper steps/s against SAC's ~75
# here (measured).
generation:
  defaults: {algorithm: sac, total_timesteps: 1000000, dataset_steps: 1000000, eval_every: 10000, eval_episodes: 10,
             calibration_episodes: 50}
  domains:
    pendulum:   # the smoke domain: no D4RL reference, so its expert return is the maximum, 200
      {algorithm: ppo, total_timesteps: 30000, eval_every: 2000, eval_episodes: 5, calibration_episodes: 10,
       calibration_tolerance: 0.25, expert_return: 200.0, dataset_steps: 10000, random_episodes: 20}

# Reference hyperparameters (DESIGN.md "Methods"): what the `paper` profile runs.
methods:
  bc:
    model: {hidden_dim: 256, n_hidden: 2}
    train: {batch_size: 256, lr: 1.0e-3, weight_decay: 0.0, schedule: constant, grad_clip: 0.0}
  dt:          # Chen et al. 2021, reference code gym/: K 20, embed 128, 3 layers, 1 head, dropout 0.1
    model: {context_length: 20, embed_dim: 128, n_layer: 3, n_head: 1, dropout: 0.1}
    train: {batch_size: 64, lr: 1.0e-4, weight_decay: 1.0e-4, schedule: linear-warmup, warmup_fraction: 0.1, grad_clip: 0.25}
  pssa:        # DSFormer (Huang et al. 2025), reference code gym/models/: embed 256, T 4, PTNorm, band 7
    model: &pssa_model {context_length: 20, embed_dim: 256, n_layer: 3, time_steps: 4, attn_band: 7}
    train: &spiking_train {batch_size: 64, lr: 1.0e-4, weight_decay: 1.0e-4, schedule: cosine, warmup_fraction: 0.1,
                           grad_clip: 0.25,
                           bf16: auto}   # bf16 autocast where the CPU (AVX512-BF16 / AMX) or GPU runs it natively; the `precision` profile checks it
  sdmb:        # PSSA + the bottleneck (eqs. 6-11), the paper as written in every profile: R_t = the per-step reward,
    # Algorithm 1's trained neuron parameters; the paper gives none of the coefficients: docs/SDMB.md
    model: &sdmb_model
      <<: *pssa_model
      alpha: 2.0                              # Renyi order (2: no eigendecomposition)
      beta: 0.01                              # weight of I_alpha([S_t, A_t]; Z_t) (eq. 6's beta)
      reward_weight: 1.0                      # weight of -log p(R_t | Z_t), i.e. of I(Z_t; R_t) (eq. 11's beta)
      lam: 0.001                              # weight of -H_alpha(Z_t) (eq. 9's lambda)
      bottleneck_layer: "blocks.{last}.mlp.lif2"
      bottleneck_tokens: null                 # null: the last real token of each window (n = batch size)
      input_width: 1.0                        # Gaussian kernel width for [s, a], times sqrt(dim)
      rate_width: 0.25                        # Gaussian kernel width for firing rates, times sqrt(dim)
      reward_target: reward                   # R_t of eq. 11: the per-step reward r_t (sdmb-rtg reads it as the return-to-go)
      train_neurons: true                     # Algorithm 1 updates the neuron parameters (tau, threshold) with the weights
    train: {<<: *spiking_train}
  sdmb-noentropy:   # table 3's ablation: SDMB with lam = 0, nothing else changed
    model:
      <<: *sdmb_model
      lam: 0.0
    train: {<<: *spiking_train}
  sdmb-rtg:          # SDMB with R_t read as the token's return-to-go (figure 1's input; pinned: docs/SDMB.md)
    model: &sdmb_rtg_model {<<: *sdmb_model, reward_target: return_to_go}
    train: {<<: *spiking_train}
  sdmb-rtg-noentropy:   # its table 3 ablation: lam = 0
    model:
      <<: *sdmb_rtg_model
      lam: 0.0
    train: {<<: *spiking_train}

profiles:
  smoke:        # CI: one tiny task made locally in seconds, one seed, every method, minutes on 2 cores
    tasks: [pendulum-medium]
    seeds: [0]
    methods: [bc, dt, pssa, sdmb, sdmb-noentropy]
    dataset_sources: [local, generate]
    train: {steps: 300, eval_every: 150, eval_episodes: 3, log_every: 50, lr: 1.0e-3}
    evaluation: {episodes: 5}
    overrides:
      dt: {model: {embed_dim: 32, n_layer: 1, context_length: 10}}
      pssa: {model: &smoke_spiking {embed_dim: 32, n_layer: 1, context_length: 10}}
      sdmb: {model: {<<: *smoke_spiking}}
      sdmb-noentropy: {model: {<<: *smoke_spiking}}
    bootstrap_reps: 200

  quick:        # default: a real but CPU-sized run, locally generated data, ~1-2 h on 2 cores
    tasks: [hopper-medium, hopper-medium-replay]
    seeds: [0, 1, 2]
    methods: [bc, dt, pssa, sdmb, sdmb-noentropy]
    dataset_sources: [local, generate]
    generation:
      domains:
        hopper: {algorithm: ppo, total_timesteps: 500000, eval_every: 10000, eval_episodes: 10, calibration_episodes: 50,
                 dataset_steps: 100000, random_episodes: 20,
                 # exploration std 0.37 (SB3's default 1.0 peaked at 1078 stochastically) and target_kl 0.015: without
                 # it PPO peaked at 1154 and collapsed after 250k; with it it passes D4RL's medium 1422 (docs/DECISIONS.md)
                 hyperparameters: {target_kl: 0.015, policy_kwargs: {log_std_init: -1.0}},
                 stop_at_medium: true}   # quick uses no expert data: PPO stops once medium is settled (260k of 500k steps)
    train: {steps: 4000, eval_every: 1000, eval_episodes: 5, log_every: 100}   # intermediate points: 5 episodes per target
    evaluation: {episodes: 50}   # final evaluation, per target: DSFormer's 50 (5 seeds x 10)
    overrides:   # CPU-sized models (the paper profile uses the reference sizes above)
      dt: {model: {embed_dim: 64, n_layer: 2, context_length: 10}}
      pssa: {model: &quick_spiking {embed_dim: 64, n_layer: 2, context_length: 10}}
      sdmb: {model: {<<: *quick_spiking}}
      sdmb-noentropy: {model: {<<: *quick_spiking}}
    bootstrap_reps: 2000

  mujoco:       # default and frozen (issues 23, 26, 27): table 1 at the CPU scale -- every method, both readings of
    # SDMB, D4RL-sized data, float32. Built across sessions (docs/MUJOCO.md: the plan, the order, the commands); each
    # task joined `tasks` once its 21 runs were recorded, so that a fresh clone's `snakemake -n` plans nothing.
    base: quick
    tasks: [hopper-medium, hopper-medium-replay, walker2d-medium, walker2d-medium-replay, halfcheetah-medium,
            halfcheetah-medium-replay, hopper-medium-expert, walker2d-medium-expert, halfcheetah-medium-expert]
    methods: [bc, dt, pssa, sdmb, sdmb-rtg, sdmb-noentropy, sdmb-rtg-noentropy]
    generation:
      domains:   # PPO, as quick (docs/DECISIONS.md: PPO against SAC); D4RL's 1M transitions per medium / expert set
        hopper: &mujoco_ppo
          {algorithm: ppo, total_timesteps: 1000000, eval_every: 10000, eval_episodes: 10, calibration_episodes: 50,
           calibration_max_episodes: 600,   # rounds of 50 until the mean is surely inside or outside 5% (docs/MUJOCO.md)
           dataset_steps: 1000000, random_episodes: 20,
           hyperparameters: {target_kl: 0.015, policy_kwargs: {log_std_init: -1.0}},
           stop_at_medium: false}   # on to the expert: the best of the 1M steps (medium is the same checkpoint as quick's)
        # walker2d and halfcheetah: rl-zoo's tuned PPO for Walker2d-v3 and HalfCheetah-v3, which both learn normalised
        # (rl-baselines3-zoo hyperparams/ppo.yml @ 00128b5; its benchmark.md @ 0088472: 3479 and 5819 after 1M steps,
        # deterministic, past D4RL's medium 2852 and 4770). HalfCheetah's ReLU is left out: an activation is a class,
        # which SB3 can store only as a pickle, and policy zips carrying pickles are refused (sdmb/data/policy_zip.py).
        walker2d:
          <<: *mujoco_ppo
          normalize: true
          hyperparameters: {batch_size: 32, n_steps: 512, gamma: 0.99, learning_rate: 5.05041e-05, ent_coef: 0.000585045,
                            clip_range: 0.1, n_epochs: 20, gae_lambda: 0.95, max_grad_norm: 1.0, vf_coef: 0.871923,
                            # hopper's exploration std 0.37: with SB3's 1.0 the sampled return was 1885 at 1M (docs/MUJOCO.md)
                            policy_kwargs: {log_std_init: -1.0}}
        halfcheetah:
          <<: *mujoco_ppo
          normalize: true
          hyperparameters: {batch_size: 64, n_steps: 512, gamma: 0.98, learning_rate: 2.0633e-05, ent_coef: 0.000401762,
                            clip_range: 0.1, n_epochs: 20, gae_lambda: 0.92, max_grad_norm: 0.8, vf_coef: 0.58096,
                            policy_kwargs: {log_std_init: -2.0, ortho_init: false,
                                            net_arch: {pi: [256, 256], vf: [256, 256]}}}
    overrides:   # quick's CPU sizes; the spiking methods in float32, which reproduces on every x86 CPU (bf16 does not)
      dt: {model: {embed_dim: 64, n_layer: 2, context_length: 10}}
      pssa: {model: {<<: *quick_spiking}, train: &fp32 {bf16: false}}
      sdmb:   # the paper as written: R_t = the reward, Algorithm 1's trained neuron parameters (docs/SDMB.md)
        model: &as_written {<<: *quick_spiking, reward_target: reward, train_neurons: true}
        train: *fp32
      sdmb-noentropy: {model: {<<: *as_written}, train: *fp32}
      sdmb-rtg: {model: &rtg_trained {<<: *quick_spiking, train_neurons: true}, train: *fp32}
      sdmb-rtg-noentropy: {model: {<<: *rtg_trained}, train: *fp32}

  mujoco-next:  # the frozen profile's next tasks, built across sessions into out/mujoco-next/ (its records committed as
    # they land, docs/MUJOCO.md); a task moves to mujoco.tasks once its 21 runs are recorded. Its settings are mujoco's
    # own (`base: mujoco`), so its stamps, and so its runs' records, are the ones the frozen tree would hold.
    # Empty since all seven tasks it made joined mujoco (2026-12-24); the frozen runs it made name it as their profile.
    base: mujoco
    tasks: []

  mujoco16k:    # issue 40: the verdicts' profile -- mujoco's data, sizes, schedules and protocol at the budget the budget
    # ladder chose (16,000 steps; results/studies/ladder/budget.md, docs/MUJOCO.md "The verdicts' profile"): the three
    # medium sets and hopper-medium-replay (table 4's task), every method of the tables, 3 seeds. Built across sessions
    # (`sdmb --profile mujoco16k resume --within HOURS`), its records committed as they land; ~16 h of two cores.
    base: mujoco
    tasks: [hopper-medium, walker2d-medium, halfcheetah-medium, hopper-medium-replay]
    train: {steps: 16000, eval_every: 2000}   # the ladder's rungs: an evaluation point every 2000 steps

  # ---- studies (issue 11; docs/STUDIES.md has the commands and the CPU-time estimates) ----------------
  # Scale: the quick profile's CPU sizes (embed 64, 2 blocks, K 10; DT embed 64, 2 layers), 4000 steps,
  # batch 64 -- not the paper's (embed 256, 3 blocks, K 20, 100k steps).
  sensitivity:  # one-at-a-time sweeps of SDMB's coefficients around its defaults; `sdmb` itself is the default point
    base: quick   # the quick profile's data, models and protocol (config.resolve_profile): comparable with its tables
    tasks: [hopper-medium]
    seeds: [0, 1, 2]
    methods: [pssa, sdmb]
    sweeps:       # each value expands into a variant `sdmb@key=value` (sdmb/models/variants.py); the default's value is `sdmb`
      sdmb:
        beta: [0, 0.001, 0.01, 0.1, 1]
        lam: [0, 0.001, 0.01, 0.1]
        reward_weight: [0, 0.1, 1]
        reward_target: [return_to_go, reward]
        # default: blocks.{last}.mlp.lif2, the last block's MLP hidden layer; blocks.-1 = the last block
        bottleneck_layer: [blocks.-1.attn.attn_lif, blocks.-1.attn.q_lif]

  readings:     # issue 23: each reading of R_t with constant neurons (DSFormer's LIF) beside the mujoco profile's
    # trained ones (Algorithm 1): the same data, sizes and seeds, so its runs pair with the mujoco tree's
    # (docs/SDMB.md). PSSA keeps its constants there, as its reference does. Its 12 runs: results/studies/readings/.
    base: mujoco
    tasks: [hopper-medium, hopper-medium-replay]
    methods: [sdmb@train_neurons=false, sdmb-rtg@train_neurons=false]

  ladder:       # issue 40: each baseline's score against its training budget and learning-rate schedule on the frozen
    # profile's data (docs/STUDIES.md "Budget ladder"): steps and schedule are variant settings, so one tree and one copy
    # of the data hold every point; the 4000-step points with each method's own schedule are the frozen runs. DT's
    # reference keeps lr 1e-4 after its warm-up (linear-warmup); PSSA's anneals it to 0 at the budget (cosine); each is
    # also run with the other's. One seed first, 3 at the points that decide; ~4.3 h of a core per task (measured costs).
    base: mujoco
    tasks: [hopper-medium, walker2d-medium, halfcheetah-medium]
    seeds: [0, 1, 2]   # the whole ladder; made seed 0 first, then 1 and 2 at the rungs that decide (docs/STUDIES.md)
    methods: [dt@schedule=cosine, dt@steps=16000, dt@steps=16000@schedule=cosine, dt@steps=50000,
              dt@steps=50000@schedule=cosine, pssa@schedule=linear-warmup, pssa@steps=16000, pssa@steps=50000,
              bc@steps=16000, bc@steps=50000]
    train: {eval_every: 2000}
  noise:        # dataset noise at 0.1, 0.2, 0.5 of each dimension's std (0 = the clean task)
    # observations at every level, actions at 0.2: the issue's minimum, what 2 CPU cores allowed
    # (~1.7 h); add hopper-medium+act0.1 and +act0.5 for the full action axis (~50 min more)
    tasks: [hopper-medium, hopper-medium+obs0.1, hopper-medium+obs0.2, hopper-medium+obs0.5,
            hopper-medium+act0.2]
    base: quick
    methods: [bc, dt, pssa, sdmb, sdmb-noentropy]

  noise-eval0.1:   # observation noise at evaluation time only (trained on clean data), one profile per level
    base: quick
    tasks: [hopper-medium]
    evaluation: {obs_noise: 0.1}
  noise-eval0.2: {base: noise-eval0.1, evaluation: {obs_noise: 0.2}}
  noise-eval0.5: {base: noise-eval0.1, evaluation: {obs_noise: 0.5}}

  precision:    # issue 12: bf16 autocast (the spiking methods' `bf16: auto`) against float32 on the real task
    base: quick
    tasks: [hopper-medium]
    methods: [pssa, pssa@bf16=false, sdmb, sdmb@bf16=false]

  smoke-noise:  # CI: one noisy level end to end (tests/test_noise.py makes the clean parent first; BC only: seconds)
    tasks: [pendulum-medium+obs0.2]
    seeds: [0]
    methods: [bc]
    dataset_sources: [local]
    train: {steps: 100, eval_every: 50, eval_episodes: 2, log_every: 50, lr: 1.0e-3}
    evaluation: {episodes: 3, obs_noise: 0.1}
    bootstrap_reps: 100

  paper:        # the paper's protocol: all 21 tasks, reference sizes and steps; for a GPU or a cluster
    tasks: [halfcheetah-medium, halfcheetah-medium-replay, halfcheetah-medium-expert,
            hopper-medium, hopper-medium-replay, hopper-medium-expert,
            walker2d-medium, walker2d-medium-replay, walker2d-medium-expert,
            pen-expert, pen-human, pen-cloned, door-expert, door-human, door-cloned,
            hammer-expert, hammer-human, hammer-cloned, relocate-expert, relocate-human, relocate-cloned]
    seeds: [0, 1, 2, 3, 4]
    methods: [bc, dt, pssa, sdmb, sdmb-noentropy]
    # D4RL's own files (~/.d4rl/datasets or $D4RL_DATASET_DIR; Adroit: Minari's D4RL/ copies), then generation;
    # Minari's mujoco/*-v0 are not D4RL's data: add `minari` to use them (docs/DECISIONS.md)
    dataset_sources: [local, d4rl, generate]
    train: {steps: 100000, eval_every: 10000, eval_episodes: 10}
    evaluation: {episodes: 100}   # final evaluation, per target: DT's and CORL's 100
    bootstrap_reps: 50000

  paper-mini:   # the paper profile in miniature (tests/test_paper_mini.py): its rules, methods and reference sizes, tiny everything else
    # One MuJoCo task per domain and per level (each domain's behaviour learner, the medium, replay and
    # medium + expert paths) on locally generated data, and one Adroit task per level (human, cloned,
    # expert) on locally made stand-ins in the published D4RL/<env>/<level>-v2 Minari format
    # (sdmb/data/standins.py; labelled as such in dataset.json and the tables). Its scores measure
    # nothing: 2 training steps, evaluation episodes capped at 30 steps. It checks that the paper
    # profile's path runs end to end without a network, in minutes on 2 cores; all nine MuJoCo rows
    # with real numbers are the `mujoco` profile's.
    tasks: [halfcheetah-medium-expert, hopper-medium-replay, walker2d-medium,
            pen-human, door-cloned, hammer-expert]
    seeds: [0]
    methods: [bc, dt, pssa, sdmb]   # the paper's without sdmb-noentropy: sdmb's code with lam = 0 (the smoke profile runs it)
    dataset_sources: [local, standin, generate]   # standin: Adroit only; MuJoCo falls through to generate
    generation:   # tiny PPO behaviour policies and datasets; for Adroit, dataset_steps and seed size the stand-in
      defaults: {algorithm: ppo, total_timesteps: 1024, eval_every: 512, eval_episodes: 1, dataset_steps: 1000,
                 random_episodes: 2, hyperparameters: {n_steps: 256}}
      domains:
        pen: {dataset_steps: 600}
        door: {dataset_steps: 600}
        hammer: {dataset_steps: 600}
    # A reference-size PSSA / SDMB step costs ~1 s of CPU here and DT ~0.3 s; 60 trainings must fit in CI's minutes.
    train: {steps: 2, eval_every: 1, eval_episodes: 1, log_every: 1}
    evaluation: {episodes: 1, max_episode_steps: 30}   # the cap also applies to training's evaluations and to energy's rollouts
    bootstrap_reps: 200
