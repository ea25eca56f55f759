# Two-stage training on the quickstart's synthetic data: an LSTM head on the frozen features of its F-CNN.
#
# Reproduces in miniature the LSTM row of the paper's Table 2 (recurrent heads on CNN features) and its
# two-stage recipe: the feed-forward F-CNN trained by configs/quickstart.yaml is frozen, its latent vector of
# every frame is written once to the feature cache, and the released recurrent head (two LSTM layers of 150 and
# 100 units, dense 50 -> 40 -> 7) learns from windows of 10 steps of those features, fused (AUG) with the robot
# state and camera calibration.
# Data: the quickstart's 80 synthetic trials in data/synthetic, with the quickstart's synthetic settings, so
# whichever of them runs first writes the same data (split by trial: 45 train, 19 validation, 16 test; seed 0).
# Budget (2 CPU cores, after the quickstart): about a minute, of which encoding the 80 trials' frames once is
# about 15 s; an estimate from tiny-data runs, not a benchmark.
# On a GPU (full variant): --trainer.accelerator gpu --trainer.max_epochs 50; the head is small, so the GPU
# mostly speeds up the one-off encoding.
#
# The encoder checkpoint is given on the command line (the quickstart's best.ckpt; the version folder is the
# one its fit printed). image_size and grayscale must be those of the encoder (they are: quickstart values):
#
#   python -m dlfd_lightning fit --config configs/quickstart.yaml
#   python -m dlfd_lightning fit --config configs/synthetic/lstm.yaml \
#       --data.frames.encoder_ckpt outputs/quickstart/lightning_logs/version_0/checkpoints/best.ckpt
#   python -m dlfd_lightning test --config configs/synthetic/lstm.yaml \
#       --data.frames.encoder_ckpt outputs/quickstart/lightning_logs/version_0/checkpoints/best.ckpt --ckpt_path HEAD.ckpt
#
# For GRU or simple-RNN heads: --model.init_args.head gru (or rnn); for the dense head: dense.
seed_everything: 0
test_after_fit: true
trainer:
  max_epochs: 20
  accelerator: cpu
  devices: 1
  log_every_n_steps: 10
  default_root_dir: outputs/synthetic/lstm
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
    head: lstm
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
