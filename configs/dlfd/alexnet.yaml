# AlexNet on the real d-lfd data (a Table-1 feed-forward model of the paper, CPU-sized).
#
# Reproduces: the AlexNet row of the paper's Table 1 (feed-forward CNNs): torchvision's AlexNet conv stack (without
# its last max pool and its fc layers, globally pooled to 256 features; see dlfd_lightning/models/backbones.py)
# encodes each frame in place of the F-CNN, with the same AUG block (image features + robot-state MLP + calibration
# MLP) and dense 80 -> 20 -> 7 head as configs/dlfd/fcnn.yaml, predicting the next commanded pose of Arm 2 as a
# delta from its current pose.
# Split: the same as fcnn.yaml (by trial within trials 1-50: 80/20 train/test, 30% of training trials for
# validation, seed 0), as are views, window, image size and sample stride: the Table-1 configs differ in the encoder
# and the number of epochs only.
# Budget (2 CPU cores; an estimate from measured rates, not a benchmark): 6 epochs of 2,314 training windows
# (4 frames each) and 1,013 validation windows, about 121 s an epoch, plus about 1 minute to build the frame cache
# once and 13 s of test: about 13.5 minutes. Rates measured on 2 cores at 122x155, forward+backward: 0.3M-param
# CNN 42 images/s, ResNet18 41, AlexNet 25, GoogLeNet 24, VGG19 2; assumed 3.5x faster at 61x78 (4x fewer pixels)
# and 3x faster forward-only (validation, test). trainer.max_time stops the fit after 16 minutes should this machine
# be slower (the last validation and the test still run), so the whole run stays within about 20 minutes.
# Measured (2 CPU cores, frame cache already built): 1 min 18 s for the whole run, 6 epochs of about 9 s of training
# each (AlexNet's stride-4 first layer makes it cheap at 61x78), then the validation and test tables; 1.08 GB peak
# resident memory. The estimate above is far too high.
# Full (GPU) variant: frames at half the video size, every sample, 50 epochs, no time limit:
#   python -m dlfd_lightning fit --config configs/dlfd/alexnet.yaml --data.source.root ../shared/d-lfd \
#       --data.frames.image_size '[122, 155]' --data.windows.sample_stride 1 --trainer.max_epochs 50 --trainer.max_time null
#
#   python -m dlfd_lightning fit --config configs/dlfd/alexnet.yaml --data.source.root ../shared/d-lfd
#   python -m dlfd_lightning test --config configs/dlfd/alexnet.yaml --data.source.root ../shared/d-lfd --ckpt_path CKPT
# (fit already ends with the test table of its best checkpoint: test_after_fit)
seed_everything: 0
test_after_fit: true
trainer:
  max_epochs: 6
  max_time: "00:00:16:00"
  accelerator: auto
  devices: 1
  log_every_n_steps: 20
  default_root_dir: outputs/dlfd/alexnet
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
      backbone: alexnet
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
