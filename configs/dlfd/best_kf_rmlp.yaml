# KF-RMLP on the frozen features and fusion of the recommended model's encoder (the zoo entry fcnn_dlfd_p1),
# trained on trials 1-40 by the extended Kalman filter, with a 95% band on every prediction.
#
# What it is: KFRMLPTask: fcnn_dlfd_p1's trained AUG fusion (30 image + 25 state + 25 calibration features, kept
# fixed) feeds a RecurrentMLP of 20 self-recurrent tanh neurons over windows of 10 steps, whose output is its
# correction to last_command for the next command (horizon 1, the paper's target: 25 steps would make the
# filter's covariance 5,315 x 5,315); the global EKF updates its 1,787 weights once per batch. The band comes
# from the filter's covariance and is calibrated on the validation trials (best-calibrated.ckpt). The zoo
# entry kf_rmlp_dlfd_p1 is that calibrated checkpoint.
# The state options are the encoder's (its fusion reads them). The filter: a tight prior (p0 1e-4), constant
# measurement noise, no process noise (see the comment at the settings).
# Split: train 1-40, validation 41-45, test 46-50: the encoder's own.
# Measured on 2 CPU cores, the feature cache built: 33 s (3 epochs of 72 updates, then the tables). Mean
# position error (mm) at the next command, model vs last_command: validation 0.01183 vs 0.01184, test 0.01231
# vs 0.01240 (a tie, 0.7% on test); the calibrated 95% band holds 95.5% / 94.3% of the positions, 0.039 mm wide.
#
#   python -m dlfd_lightning fit --config configs/dlfd/best_kf_rmlp.yaml --data.source.root ../shared/d-lfd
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
