# The zoo entry kf_rmlp_dlfd_p1: configs/dlfd/best_kf_rmlp.yaml (KF-RMLP on the frozen features and fusion of
# the zoo entry fcnn_dlfd_p1's encoder; trials 1-40, validation 41-45, test 46-50). Trained and exported with:
#
#   python -m dlfd_lightning fit --config configs/dlfd/best_kf_rmlp.yaml --data.source.root ../shared/d-lfd
#   python -m dlfd_lightning zoo export OUT/checkpoints/best-calibrated.ckpt zoo/kf_rmlp_dlfd_p1
seed_everything: 0
test_after_fit: true
trainer:
  max_epochs: 3
  accelerator: cpu  # the update is a few dense float64 products; the filter runs on one process
  devices: 1
  log_every_n_steps: 20
  default_root_dir: outputs/dlfd/best_kf_rmlp
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        filename: best  # the best validation epoch's weights, under one name
        monitor: val/loss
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
      # a tight prior and no annealing: the horizon-1 correction is mostly noise (r = 1: its standardised
      # variance), and every looser filter (p0 0.01 to 1, r annealed to 0.1, q 1e-3) fitted the training trials
      # and lost to last_command on validation by 10-27%
      p0: 1.0e-04
      r: 1.0
      r_min: 1.0
      q: 0.0
      q_min: 0.0
      anneal_steps: 3000
      mode: global
    residual_to: last_command
data:
  source:
    root: ../shared/d-lfd
    views: [p1_left]
    sync: auto
  split:
    train_trials: [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21, 22, 23, 24, 25, 26, 27, 28, 29, 30, 31, 32, 33, 34, 35, 36, 37, 38, 39, 40]
    val_trials: [41, 42, 43, 44, 45]
    test_trials: [46, 47, 48, 49, 50]
  frames:
    encoder_ckpt: zoo:fcnn_dlfd_p1
    image_size: [61, 78]
  windows:
    window: 10
    sample_stride: 3
    horizon: 1
  state:
    command_history: 3
    include_velocity: true
    include_progress: true
    include_pose: false
  loader:
    batch_size: 32
    num_workers: 1
