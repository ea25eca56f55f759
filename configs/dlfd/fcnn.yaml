# F-CNN on the real d-lfd data (the paper's Table-1 feed-forward model, CPU-sized).
#
# Reproduces: the per-frame F-CNN (blocks of 3x3 convolutions, filters doubling) with the AUG block
# (image features + robot-state MLP + calibration MLP) and the dense 80 -> 20 -> 7 head, predicting the
# next commanded pose of Arm 2 as a delta from its current pose.
# Split: by trial within trials 1-50 (80/20 train/test, 30% of training trials for validation, seed 0).
# Budget: 2 views at 61x78, every 2nd sample, 10 epochs: measured 16 min 54 s on 2 CPU cores including the
# frame-cache build and the final test, with other jobs sharing the cores (expect less on an idle machine).
# Alone on the cores with the frame cache built, the same fit (plus the cross target) took 10 min 7 s.
# For a GPU, raise widths to (64, 128, 256, 512), the image size to (122, 155), sample_stride to 1 and
# max_epochs to 50.
#
#   python -m dlfd_lightning fit --config configs/dlfd/fcnn.yaml --data.source.root ../shared/d-lfd
#   python -m dlfd_lightning test --config configs/dlfd/fcnn.yaml --data.source.root ../shared/d-lfd --ckpt_path CKPT
# (fit already ends with the test table of its best checkpoint: test_after_fit)
seed_everything: 0
test_after_fit: true
trainer:
  max_epochs: 10
  accelerator: auto
  devices: 1
  log_every_n_steps: 20
  default_root_dir: outputs/dlfd/fcnn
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
        widths: [16, 32, 64, 128]
    fusion:
      image_features: 30
      state_features: 25
      calibration_features: 25
    head_hidden: [20]
    optimizer:
      class_path: torch.optim.Adam
      init_args:
        lr: 0.001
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
    window: 2
    sample_stride: 2
  loader:
    batch_size: 32
    num_workers: 1
