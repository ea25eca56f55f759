# VGG19 on the real d-lfd data (a Table-1 feed-forward model of the paper, drastically cut for the CPU).
#
# Reproduces: the VGG19 row of the paper's Table 1 (feed-forward CNNs): torchvision's VGG19 conv stack (no
# BatchNorm; fc layers dropped, globally pooled to 512 features; see dlfd_lightning/models/backbones.py) encodes
# each frame in place of the F-CNN, with the same AUG block (image features + robot-state MLP + calibration MLP) and
# dense 80 -> 20 -> 7 head as configs/dlfd/fcnn.yaml, predicting the next commanded pose of Arm 2 as a delta from
# its current pose.
# Split: trials taken from fcnn.yaml's split (by trial within trials 1-50, seed 0): half of its training trials
# (every 2nd), 3 of its 12 validation trials and all 10 of its test trials, so the test table compares with the
# other Table-1 configs. Views, window and image size are fcnn.yaml's; the sample stride is 4 (not 2).
# Budget (2 CPU cores; an estimate from measured rates, not a benchmark): VGG19 is about 20x slower than the other
# backbones, so 2 epochs of 571 training windows (4 frames each, about 326 s an epoch) and 133 validation windows
# (25 s), the sanity check (12 s), 438 test windows (83 s) and the frame cache of these 27 trials (30 s): about
# 14 minutes. It shows that VGG19 runs and starts to learn, no more; the Table-1 comparison needs the full variant
# on a GPU. Rates measured on 2 cores at 122x155, forward+backward: 0.3M-param CNN 42 images/s, ResNet18 41,
# AlexNet 25, GoogLeNet 24, VGG19 2; assumed 3.5x faster at 61x78 (4x fewer pixels) and 3x faster forward-only
# (validation, test). trainer.max_time stops the fit after 16 minutes should this machine be slower (the last
# validation and the test still run), so the whole run stays within about 20 minutes.
# Measured (2 CPU cores, frame cache already built): 5 min 56 s for the whole run, 2 epochs of about 2 min 20 s of
# training each, then the validation and test tables; 2.53 GB peak resident memory.
# Full (GPU) variant: frames at half the video size, every sample, 50 epochs, no time limit:
#   python -m dlfd_lightning fit --config configs/dlfd/vgg19.yaml --data.source.root ../shared/d-lfd \
#       --data.frames.image_size '[122, 155]' --data.windows.sample_stride 1 --trainer.max_epochs 50 --trainer.max_time null \
#       --data.split.train_trials null --data.split.val_trials null --data.split.test_trials null
#
#   python -m dlfd_lightning fit --config configs/dlfd/vgg19.yaml --data.source.root ../shared/d-lfd
#   python -m dlfd_lightning test --config configs/dlfd/vgg19.yaml --data.source.root ../shared/d-lfd --ckpt_path CKPT
# (fit already ends with the test table of its best checkpoint: test_after_fit)
seed_everything: 0
test_after_fit: true
trainer:
  max_epochs: 2
  max_time: "00:00:16:00"
  accelerator: auto
  devices: 1
  log_every_n_steps: 20
  default_root_dir: outputs/dlfd/vgg19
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
      backbone: vgg19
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
    # half of fcnn.yaml's training trials, a quarter of its validation trials, all of its test trials
    train_trials: [1, 8, 10, 14, 16, 18, 29, 32, 34, 38, 41, 43, 45, 49]
    val_trials: [2, 20, 31]
    test_trials: [3, 4, 5, 19, 21, 24, 25, 27, 35, 37]
  frames:
    image_size: [61, 78]
  windows:
    window: 2
    sample_stride: 4
  loader:
    batch_size: 32
    num_workers: 1
