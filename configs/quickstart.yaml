# Quickstart: a small F-CNN on embedded synthetic needle-insertion data, on 2 CPU cores in a few minutes.
#
# On first use the data module writes 40 synthetic trials (the d-lfd layout: Data.mat, six camera videos,
# calibration) to data/synthetic, decodes two views into the frame cache, trains, and `test` prints the
# model beside the persistence and constant-velocity baselines on the held-out test trials.
#
#   python -m dlfd_lightning fit --config configs/quickstart.yaml
#   python -m dlfd_lightning test --config configs/quickstart.yaml --ckpt_path outputs/quickstart/lightning_logs/version_0/checkpoints/last.ckpt
seed_everything: 0
test_after_fit: true
trainer:
  max_epochs: 15
  accelerator: cpu
  devices: 1
  log_every_n_steps: 10
  default_root_dir: outputs/quickstart
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        monitor: val/model/AE
        mode: min
        save_last: true
model:
  class_path: dlfd_lightning.tasks.regression.CNNRegressionTask
  init_args:
    backbone: fcnn
    backbone_kwargs:
      widths: [16, 32, 64]
      spatial_softmax: true
    image_features: 30
    state_features: 25
    calibration_features: 25
    head_hidden: [20]
    optimizer:
      class_path: torch.optim.Adam
      init_args:
        lr: 0.001
data:
  root: data/synthetic
  synthetic_trials: 40
  synthetic_samples: [60, 90]
  views: [p1_left, p2_left]
  window: 1
  image_size: [61, 78]
  batch_size: 32
