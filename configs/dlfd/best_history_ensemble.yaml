# Five of best_history.yaml's models bagged: the recommended predictor of the real data's next 25 commands
# (1 s ahead), with a confidence band.
#
# What it is: EnsembleTask over five RecurrentTask members of configs/dlfd/best_history.yaml (a dense head over
# 25 steps of the features of the zoo entry fcnn_dlfd_p1's encoder and the state, no trial progress), member k
# trained on a bootstrap resample of the training trials (drawn with replacement, seed k); the prediction is
# the members' mean, their spread the band, calibrated on the validation trials. The zoo entry
# dense_ensemble_dlfd_p1 is this config's ensemble-calibrated.ckpt.
# Split: train 1-40 (resampled per member), validation 41-45, test 46-50: the encoder's own.
# Measured on 2 CPU cores (an AMD EPYC), the feature cache built: 4 min 10 s for the five members and the
# tables. Mean position error (mm) at steps 1 / 10 / 25, model vs last_command on the same windows:
# validation 0.01225 / 0.2173 / 0.6447 vs 0.01298 / 0.2685 / 0.8798; test 0.01117 / 0.1996 / 0.6753 vs
# 0.01191 / 0.2355 / 0.9211 (5.7%, 19.1%, 26.7% and 6.3%, 15.2%, 26.7% below). Trials 41-50 together: 5.9%,
# 17.3% and 26.7% below last_command at steps 1, 10, 25.
#
#   python -m dlfd_lightning fit --config configs/dlfd/best_history_ensemble.yaml --data.source.root ../shared/d-lfd
seed_everything: 0
test_after_fit: true
# the online rule shipped with the model, chosen on the validation trials after fit and kept in the calibrated
# checkpoint: the correction re-weighted and shifted on each trial's own record, then gated toward
# last_command, the band re-scaled by its own misses (dlfd_lightning.evaluation.online; chosen on the forward
# folds: docs/cv/best_history_ensemble-forward.md)
online: adapt_offset_gate
trainer:
  max_epochs: 60
  accelerator: auto
  devices: 1
  log_every_n_steps: 20
  default_root_dir: outputs/dlfd/best_history_ensemble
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
  class_path: dlfd_lightning.tasks.ensemble.EnsembleTask
  init_args:
    members: 5
    bootstrap: trial
    member:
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
          command_offset: 0.05  # a steady servo error per window (best_history.yaml)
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
