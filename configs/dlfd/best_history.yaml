# A predictor of the real data's next 25 commands (1 s ahead) from one second of history: the second stage of
# the paper's recipe on best.yaml's encoder (the zoo entry fcnn_dlfd_p1), a dense head over 25 steps.
#
# What it is: RecurrentTask with a dense CAG head (256 -> 128) over windows of 25 steps (1 s) of the per-frame
# features of fcnn_dlfd_p1's encoder (cached once), fused (AUG) with the robot state of each step: Arm 2's last
# step and its last 3 commands as offsets from its pose. Its output is its correction to last_command at every
# horizon step h = 1 .. 25, the last layer starting at zero; L1 loss, AdamW 3e-4 with weight decay, early
# stopping on the validation loss. Why this shape: the velocity history of the last second is what tells the
# next second (best.yaml sees 2 steps); the trial's progress (displacement and samples since the start) is
# left out: with it the model learns where in a typical trial it is and predicts the typical motion, which
# costs most on a trial that is not typical (trial 42, whose Arm 2 path is 3.4 mm long; 6.5-19 mm elsewhere).
# Split: train 1-40, validation 41-45, test 46-50: the encoder's own, so no validation or test trial trained it.
# Ablation: the same command with --data.frames.blank_images true (zero features) measures what the images add.
# Every training window's commands and labels are shifted by one random offset (augment.command_offset, std
# 0.05 mm): in the training trials the commands' lead over the pose grows with the speed, and without the
# shift the model read trial 42's steady lead on a nearly still arm as motion (173% worse than last_command
# at step 10 on that trial; with it +22%).
# Measured on 2 CPU cores (an AMD EPYC), the feature cache built: 1 min 12 s. Mean position error (mm) at
# steps 1 / 10 / 25, model vs last_command on the same windows: validation 0.01230 / 0.2129 / 0.6442 vs
# 0.01298 / 0.2685 / 0.8798, test 0.01098 / 0.1942 / 0.6534 vs 0.01191 / 0.2355 / 0.9211 (seed 0; over
# seeds 0-2, 18.4% and 25.6% below at steps 10 and 25 on validation, 15.7% and 27.3% on test). Blanked
# images: within about two seed-stds of the model (seeds 0-2). Five of it bagged: best_history_ensemble.yaml,
# the recommended predictor.
#
#   python -m dlfd_lightning fit --config configs/dlfd/best_history.yaml --data.source.root ../shared/d-lfd
#   python -m dlfd_lightning fit --config configs/dlfd/best_history.yaml --data.source.root ../shared/d-lfd \
#       --data.frames.blank_images true --trainer.default_root_dir outputs/dlfd/best_history_blank
seed_everything: 0
test_after_fit: true
trainer:
  max_epochs: 60
  accelerator: auto
  devices: 1
  log_every_n_steps: 20
  default_root_dir: outputs/dlfd/best_history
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
        patience: 8
model:
  class_path: dlfd_lightning.tasks.sequence.RecurrentTask
  init_args:
    head: dense
    dense: [256, 128]
    fusion:
      image_features: 30
      state_features: 32
      calibration_features: 0
    residual_to: last_command
    loss: l1
    augment:
      # every training window's commands and labels shifted by one offset of std 0.05 mm: a steady servo
      # error, so that a constant lead of the commands alone does not read as motion (README: trial 42)
      command_offset: 0.05
    optimizer:
      class_path: torch.optim.AdamW
      init_args:
        lr: 0.0003
        weight_decay: 0.01
data:
  source:
    root: ../shared/d-lfd
    views: [p1_left]
    sync: auto
  split:
    train_trials: [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21, 22, 23, 24, 25, 26, 27, 28, 29, 30, 31, 32, 33, 34, 35, 36, 37, 38, 39, 40]
    val_trials: [41, 42, 43, 44, 45]
    test_trials: [46, 47, 48, 49, 50]
  frames:
    encoder_ckpt: zoo:fcnn_dlfd_p1
    image_size: [61, 78]
  windows:
    window: 25
    sample_stride: 1
    horizon: 25
  state:
    command_history: 3
    include_velocity: true
    include_progress: false
    include_pose: false
  loader:
    batch_size: 128
    num_workers: 1
