# Bagged GRU heads on frozen F-CNN features of the real d-lfd data: the paper's GRU ensemble (5 members).
#
# Each member is the GRU of configs/dlfd/gru.yaml (two GRU layers of 150 and 100 units, dense 50 -> 40 -> 7,
# windows of 10 steps of the fcnn.yaml encoder's features with the robot state and calibration), 10 epochs;
# member k trains on a bootstrap resample of the training trials (drawn with replacement, seed k), one
# member after another; the prediction is their mean and their spread the confidence band, calibrated on the
# validation trials (ensemble/ensemble-calibrated.ckpt). A killed run resumes with the same command.
# Split: the same as fcnn.yaml (by trial within trials 1-50, seed 0), so no test trial trained the encoder.
# Measured (2 CPU cores, the encoder's feature cache built in the same run, the cores shared with test runs at
# times): 10 min 46 s. Mean position error val / test 0.01439 / 0.01330 mm vs last_command 0.01469 / 0.01368;
# calibrated band: 96.3% of the test positions inside (raw 25.1%), width 0.066 mm.
#
#   python -m dlfd_lightning fit --config configs/dlfd/fcnn.yaml --data.source.root ../shared/d-lfd
#   python -m dlfd_lightning fit --config configs/dlfd/gru_ensemble.yaml --data.source.root ../shared/d-lfd \
#       --data.frames.encoder_ckpt outputs/dlfd/fcnn/lightning_logs/version_0/checkpoints/best.ckpt
seed_everything: 0
test_after_fit: true
trainer:
  max_epochs: 10
  accelerator: auto
  devices: 1
  log_every_n_steps: 20
  default_root_dir: outputs/dlfd/gru_ensemble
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
  class_path: dlfd_lightning.tasks.ensemble.EnsembleTask
  init_args:
    members: 5
    bootstrap: trial
    member:
      class_path: dlfd_lightning.tasks.sequence.RecurrentTask
      init_args:
        head: gru
        hidden: [150, 100]
        dense: [50, 40]
        fusion:
          image_features: 30
          state_features: 25
          calibration_features: 25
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
    window: 10
    sample_stride: 1
  loader:
    batch_size: 32
    num_workers: 1
