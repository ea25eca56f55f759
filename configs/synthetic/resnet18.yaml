# ResNet18 on the quickstart's synthetic data: the synthetic counterpart of configs/dlfd/resnet18.yaml.
#
# Reproduces in miniature the ResNet18 row of the paper's Table 1 (feed-forward CNNs): torchvision's ResNet-18
# (globally pooled to 512 features) encodes each frame, with the AUG block (image features + robot-state MLP +
# calibration MLP) and dense 80 -> 20 -> 7 head of configs/dlfd/fcnn.yaml, predicting the next commanded pose of
# Arm 2 as a delta from its current pose.
# Data: the quickstart's 80 synthetic trials in data/synthetic (written on first use by whichever synthetic config
# runs first, with the same settings, so all of them share the data and the frame cache), split by trial (45 train,
# 19 validation, 16 test; seed 0); views, window 2 and image size as configs/dlfd/fcnn.yaml.
# Budget (2 CPU cores; an estimate from measured rates, not a benchmark): 10 epochs of 1,674 training windows
# (4 frames each) and 704 validation windows, about 53 s an epoch, and 6 s of test: about 9 minutes. Rates measured
# on 2 cores at 122x155, forward+backward: 0.3M-param CNN 42 images/s, ResNet18 41, AlexNet 25, GoogLeNet 24,
# VGG19 2; assumed 3.5x faster at 61x78 (4x fewer pixels) and 3x faster forward-only (validation, test). The first
# synthetic run also writes the data (see configs/quickstart.yaml); later runs reuse it and its frame cache.
# trainer.max_time stops the fit after 12 minutes should this machine be slower.
# On a GPU: --trainer.accelerator gpu --trainer.max_time null (and for more epochs --trainer.max_epochs 50).
#
#   python -m dlfd_lightning fit --config configs/synthetic/resnet18.yaml
#   python -m dlfd_lightning test --config configs/synthetic/resnet18.yaml --ckpt_path CKPT
# (fit already ends with the test table of its best checkpoint: test_after_fit)
seed_everything: 0
test_after_fit: true
trainer:
  max_epochs: 10
  max_time: "00:00:12:00"
  accelerator: cpu
  devices: 1
  log_every_n_steps: 10
  default_root_dir: outputs/synthetic/resnet18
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
      backbone: resnet18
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
    root: data/synthetic
    views: [p1_left, p2_left]
  synthetic:
    trials: 80
    samples: [60, 90]
  frames:
    image_size: [61, 78]
  windows:
    window: 2
    sample_stride: 2  # neighbouring frames differ little; distinct trials matter more
  loader:
    batch_size: 32
