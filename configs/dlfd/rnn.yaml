# Simple-RNN (Elman, tanh) head on frozen F-CNN features of the real d-lfd data (two-stage recipe).
#
# Reproduces: the released recurrent head (two rnn layers of 150 and 100 units, dense 50 -> 40 -> 7) over
# windows of 10 steps of per-frame features, fused (AUG) with the robot state and calibration, predicting
# the next commanded pose of Arm 2 as a delta from its current pose. Stage 1 is configs/dlfd/fcnn.yaml: its
# checkpoint is the frozen encoder, given on the command line as --data.frames.encoder_ckpt; the features of every
# frame are written once to the feature cache ($DLFD_CACHE_DIR/features) and reused by every head.
# Split: the same as fcnn.yaml (by trial within trials 1-50, seed 0), so no test trial trained the encoder.
# Views, image size and grayscale must be the encoder's (fcnn.yaml's values; a mismatch is refused).
# Budget (2 CPU cores), measured: 3 min 0 s for the whole fit (30 epochs, validation and test tables) with
# the feature cache already built (encoding the frames once took 43 s in the GRU's run).
#
#   python -m dlfd_lightning fit --config configs/dlfd/fcnn.yaml --data.source.root ../shared/d-lfd
#   python -m dlfd_lightning fit --config configs/dlfd/rnn.yaml --data.source.root ../shared/d-lfd \
#       --data.frames.encoder_ckpt outputs/dlfd/fcnn/lightning_logs/version_0/checkpoints/best.ckpt
#   python -m dlfd_lightning test --config configs/dlfd/rnn.yaml --data.source.root ../shared/d-lfd \
#       --data.frames.encoder_ckpt ENCODER.ckpt --ckpt_path HEAD.ckpt
seed_everything: 0
test_after_fit: true
trainer:
  max_epochs: 30
  accelerator: auto
  devices: 1
  log_every_n_steps: 20
  default_root_dir: outputs/dlfd/rnn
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
  class_path: dlfd_lightning.tasks.sequence.RecurrentTask
  init_args:
    head: rnn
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
