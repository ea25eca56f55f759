# The recommended real-data model: an F-CNN with the robot state, correcting the last-command baseline over
# the next 25 commands of Arm 2 (1 s ahead), trained on trials 1-40.
#
# What it is: CNNRegressionTask (F-CNN 16-32-64 with spatial soft-argmax, AUG fusion, dense head) whose
# output is its standardised correction to `last_command` (the command sent at t-1 plus h times the last
# measured step) at every horizon step h = 1 .. 25; the output layer starts at zero, so the untrained model
# is that baseline. The state holds what the controller knows at t, relative to the trial: Arm 2's last step,
# its last 3 commands (as offsets from its pose) and the progress of the trial (both arms' displacement since
# the first sample, samples elapsed); absolute poses are left out (include_pose false): they differ between
# trials by more than a trial's motion, and a network recognises its training trials by them. The red-cross
# track g is an auxiliary target of the image features (cross_weight), not an input.
# Training: the mean absolute error of the standardised correction (loss l1: the error measures are means of
# absolute errors, and a squared loss chases the few sudden changes of motion), AdamW at a low learning rate
# with weight decay, random shifts of 2 px and brightness/contrast jitter of 0.2 on training frames, early
# stopping on the validation loss (the best checkpoint is tested).
# Split: train 1-40, validation 41-45, test 46-50 (51-60, the release's held-out trials, are not used).
# Ablation: the same command with --data.frames.blank_images true (zero frames) measures what the images add.
# Measured on 2 CPU cores, the frame cache built: 10 min 1 s (10 epochs of 72 batches, best epoch 7, then the
# validation and test tables). Mean position error (mm) at steps 1 / 10 / 25, model vs last_command:
# validation 0.01159 / 0.2529 / 0.8194 vs 0.01184 / 0.2700 / 0.9037; test 0.01193 / 0.2230 / 0.8282 vs
# 0.01240 / 0.2373 / 0.9331 (2-11% better at every step). Blanked images: within 0.2% of the model at every
# step (10 min 15 s): the images add nothing measurable here.
#
#   python -m dlfd_lightning fit --config configs/dlfd/best.yaml --data.source.root ../shared/d-lfd
#   python -m dlfd_lightning fit --config configs/dlfd/best.yaml --data.source.root ../shared/d-lfd \
#       --data.frames.blank_images true --trainer.default_root_dir outputs/dlfd/best_blank
seed_everything: 0
test_after_fit: true
trainer:
  max_epochs: 10
  accelerator: auto
  devices: 1
  log_every_n_steps: 20
  default_root_dir: outputs/dlfd/best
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
    views: [p1_left, p2_left]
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
