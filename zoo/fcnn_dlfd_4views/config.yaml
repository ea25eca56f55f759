# The zoo entry fcnn_dlfd_4views: configs/dlfd/best.yaml on the four released views (trials 1-40, validation
# 41-45, test 46-50). Trained with:
#
#   python -m dlfd_lightning fit --config configs/dlfd/best.yaml --data.source.root ../shared/d-lfd \
#       --data.source.views "[p1_left, p1_right, p2_left, p2_right]"
seed_everything: 0
test_after_fit: true
trainer:
  max_epochs: 10
  accelerator: auto
  devices: 1
  log_every_n_steps: 20
  default_root_dir: outputs/zoo/fcnn_dlfd_4views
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
    - class_path: lightning.pytorch.callbacks.EarlyStopping
      init_args:
        monitor: val/loss
        mode: min
        patience: 3
model:
  class_path: dlfd_lightning.tasks.regression.CNNRegressionTask
  init_args:
    encoder:
      backbone: fcnn
      kwargs:
        widths: [16, 32, 64]
        spatial_softmax: true
    cross_weight: 10.0
    fusion:
      image_features: 30
      state_features: 25
      calibration_features: 25
    head_hidden: [64]
    residual_to: last_command
    loss: l1
    augment:
      shift: 2
      jitter: 0.2
    optimizer:
      class_path: torch.optim.AdamW
      init_args:
        lr: 0.0001
        weight_decay: 0.01
data:
  source:
    root: ../shared/d-lfd
    views: [p1_left, p1_right, p2_left, p2_right]
    sync: auto
  split:
    train_trials: [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21, 22, 23, 24, 25, 26, 27, 28, 29, 30, 31, 32, 33, 34, 35, 36, 37, 38, 39, 40]
    val_trials: [41, 42, 43, 44, 45]
    test_trials: [46, 47, 48, 49, 50]
  frames:
    image_size: [61, 78]
  windows:
    window: 2
    sample_stride: 3
    horizon: 25
  state:
    command_history: 3
    include_velocity: true
    include_progress: true
    include_pose: false
  loader:
    batch_size: 32
    num_workers: 1
