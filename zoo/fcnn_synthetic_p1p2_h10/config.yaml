# The zoo entry fcnn_synthetic_p1p2_h10: configs/quickstart.yaml over the next 10 commands, with the last 2
# commands in the state (the 80 synthetic trials of the quickstart, split by trial 45 / 19 / 16). Trained with:
#
#   python -m dlfd_lightning fit --config configs/quickstart.yaml --data.windows.horizon 10 --data.state.command_history 2
seed_everything: 0
test_after_fit: true
trainer:
  max_epochs: 15
  accelerator: cpu
  devices: 1
  log_every_n_steps: 10
  default_root_dir: outputs/zoo/fcnn_synthetic_p1p2_h10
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
  class_path: dlfd_lightning.tasks.regression.CNNRegressionTask
  init_args:
    encoder:
      backbone: fcnn
      kwargs:
        widths: [16, 32, 64]
        spatial_softmax: true
    cross_weight: 100.0
    fusion:
      image_features: 30
      state_features: 25
      calibration_features: 25
    head_hidden: [20]
    residual_to: last_command
    loss: l1
    optimizer:
      class_path: torch.optim.Adam
      init_args:
        lr: 0.001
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
    window: 1
    sample_stride: 2
    horizon: 10
  state:
    command_history: 2
  loader:
    batch_size: 32
