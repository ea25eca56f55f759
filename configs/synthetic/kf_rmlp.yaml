# KF-RMLP on the quickstart's synthetic data: a self-recurrent MLP trained by an extended Kalman filter on
# the frozen latent of the quickstart's F-CNN, with a confidence band for every prediction.
#
# Reproduces the paper's KF-RMLP in miniature: the feed-forward F-CNN trained by configs/quickstart.yaml is
# frozen; its backbone's features of every frame are written once to the feature cache, and its trained AUG
# fusion (30 image + 25 state + 25 calibration features: the 80-D latent) is copied into this model and kept
# fixed. A RecurrentMLP (one hidden layer of 20 self-recurrent tanh neurons, 7 outputs; n = 1787 weights)
# reads windows of 10 steps of that latent and is trained by the global EKF, one multi-stream update per
# batch (no gradients, no learning rate). After fit the 95% band from P is calibrated on the validation
# trials (<best>-calibrated.ckpt); the tables add the band raw and calibrated: cover95 (% of label positions
# inside it), width_mm and nll.
# Data: the quickstart's 80 synthetic trials in data/synthetic, with the quickstart's synthetic settings, so
# whichever of them runs first writes the same data (split by trial: 45 train, 19 validation, 16 test; seed 0),
# and the copied fusion meets inputs standardised with the statistics it was trained with.
# Filter settings: P0 = I, R annealed 1 -> 0.1 and Q 1e-3 -> 1e-6 over the run's ~500 updates (chosen on
# tiny synthetic runs).
# Budget (2 CPU cores, after the quickstart): about 50 EKF updates an epoch (45 training trials, every 2nd
# sample, batch 32) of 0.2-0.3 s each on a busy 2-core machine: 15-20 s an epoch with validation, about 3 minutes for the
# 10 epochs; an estimate from tiny-data timings (benchmarks/kf_rmlp_vs_gru.py), not a benchmark.
#
# The encoder checkpoint is given on the command line (the quickstart's best.ckpt; the version folder is the
# one its fit printed). image_size, grayscale and the fusion widths must be those of the encoder (they are):
#
#   python -m dlfd_lightning fit --config configs/quickstart.yaml
#   python -m dlfd_lightning fit --config configs/synthetic/kf_rmlp.yaml \
#       --data.frames.encoder_ckpt outputs/quickstart/lightning_logs/version_0/checkpoints/best.ckpt
#   python -m dlfd_lightning test --config configs/synthetic/kf_rmlp.yaml \
#       --data.frames.encoder_ckpt outputs/quickstart/lightning_logs/version_0/checkpoints/best.ckpt --ckpt_path KF.ckpt
#
# Node-decoupled EKF instead of the global one: --model.init_args.filter.mode neuron.
seed_everything: 0
test_after_fit: true
trainer:
  max_epochs: 10
  accelerator: cpu
  devices: 1
  log_every_n_steps: 10
  default_root_dir: outputs/synthetic/kf_rmlp
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        filename: best  # the best validation epoch's weights, under one name
        monitor: val/model/AE
        mode: min
    # the newest weights, rewritten at every epoch's end: what a killed run resumes from (since Lightning
    # 2.6, save_last copies the best checkpoint, not the newest)
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        filename: last
model:
  class_path: dlfd_lightning.tasks.kf_rmlp.KFRMLPTask
  init_args:
    hidden_sizes: [20]
    activation: tanh
    fusion:
      image_features: 30
      state_features: 25
      calibration_features: 25
    filter:
      p0: 1.0
      r: 1.0
      r_min: 0.1
      q: 0.001
      q_min: 1.0e-06
      anneal_steps: 500
      mode: global
data:
  source:
    root: data/synthetic
    views: [p1_left, p2_left]
  synthetic:
    trials: 80
    samples: [60, 90]
  frames:
    image_size: [61, 78]
  windows:
    window: 10
    sample_stride: 2  # neighbouring frames differ little; distinct trials matter more
  state:  # the quickstart's, whose features (and fusion) this model reads
    include_velocity: true
    command_history: 3
  loader:
    batch_size: 32
