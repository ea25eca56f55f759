# KF-RMLP on frozen F-CNN features of the real d-lfd data: the paper's EKF-trained self-recurrent MLP.
#
# Reproduces: the KF-RMLP of the paper, two-stage. Stage 1 is configs/dlfd/fcnn.yaml; its checkpoint is the
# frozen encoder, given on the command line as --data.frames.encoder_ckpt. Its backbone's features of every
# frame are written once to the feature cache ($DLFD_CACHE_DIR/features) and its trained AUG fusion (30 image + 25
# state + 25 calibration features: the 80-D latent) is copied into this model and kept fixed. A RecurrentMLP
# (one hidden layer of 20 self-recurrent tanh neurons, 7 outputs: n = 1787 weights) reads windows of 10
# steps of that latent and is trained by the global extended Kalman filter (P: 1787 x 1787 float64, 26 MB),
# one multi-stream update per batch of 32 windows (224 scalar measurements), predicting the next commanded
# pose of Arm 2 as a delta from its current pose. Every prediction gets a 95% band from P; `test` prints the
# usual table (model beside the persistence, constant-velocity and last-command baselines) plus the band,
# raw and calibrated on the validation trials (<best>-calibrated.ckpt): cover95 (% of label positions inside
# it), width_mm and nll.
# Filter settings: P0 = I, R annealed 1 -> 0.1 and Q 1e-3 -> 1e-6 over the run's ~3000 updates; chosen on
# tiny synthetic runs, not tuned on d-lfd (the test trials stay unseen).
# Split: the same as fcnn.yaml (by trial within trials 1-50, seed 0), so no test trial trained the encoder,
# and the fusion meets inputs standardised with the statistics it was trained with.
# Views, image size and grayscale must be the encoder's (fcnn.yaml's values; a mismatch is refused).
# Budget (2 CPU cores), measured: 3 min 44 s for the whole fit (20 epochs of 145 global-EKF updates,
# validation, test with the 95% band) with the feature cache already built (43 s in the GRU's run).
#
#   python -m dlfd_lightning fit --config configs/dlfd/fcnn.yaml --data.source.root ../shared/d-lfd
#   python -m dlfd_lightning fit --config configs/dlfd/kf_rmlp.yaml --data.source.root ../shared/d-lfd \
#       --data.frames.encoder_ckpt outputs/dlfd/fcnn/lightning_logs/version_0/checkpoints/best.ckpt
#   python -m dlfd_lightning test --config configs/dlfd/kf_rmlp.yaml --data.source.root ../shared/d-lfd \
#       --data.frames.encoder_ckpt ENCODER.ckpt --ckpt_path KF.ckpt
#
# Node-decoupled EKF (one 82- or 21-weight block per neuron, far cheaper per update): --model.init_args.filter.mode neuron.
seed_everything: 0
test_after_fit: true
trainer:
  max_epochs: 20
  accelerator: cpu  # the update is a few dense float64 products; the filter runs on one process
  devices: 1
  log_every_n_steps: 20
  default_root_dir: outputs/dlfd/kf_rmlp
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
      anneal_steps: 3000
      mode: global
data:
  source:
    root: ../shared/d-lfd
    views: [p1_left, p2_left]
    sync: auto
  split:
    # tune on the public trials only: 51-60 are the held-out test trials of the release
    trials: [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21, 22, 23, 24, 25, 26, 27, 28, 29, 30, 31, 32, 33, 34, 35, 36, 37, 38, 39, 40, 41, 42, 43, 44, 45, 46, 47, 48, 49, 50]
  frames:
    image_size: [61, 78]
  windows:
    window: 10
    sample_stride: 1
  loader:
    batch_size: 32
    num_workers: 1
